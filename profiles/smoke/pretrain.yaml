# Smoke profile: both pre-trainings take seconds: two steps of two samples at 64x96 (the smallest size whose
# stride-32 features still take the decoders' reflection padding), no loader workers, frames read on demand.
pretrain:
  common:
    height: 64
    width: 96
    cache: false
    inference_batch_size: 32
    step_stride: 10
    train:
      epochs: 1
      batch_size: 2
      max_steps_per_epoch: 2
      num_workers: 0
      log_every: 1
      disp_image_every: 2
      checkpoint_every: 0
  scdepth:
    train: {max_steps_per_epoch: 2}
