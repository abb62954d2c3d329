# Paper profile: the published training settings (MonoDepth2: 640x192, Adam 1e-4, batch 12, 20 epochs, lr x0.1
# at epoch 15; SC-Depth at 832x256). Real KITTI frames are decoded on demand (an in-memory cache of the
# ~20k resized training frames would need ~8 GB).
pretrain:
  common:
    height: 192
    width: 640
    cache: false
    inference_batch_size: 16
    step_stride: 10
    train:
      epochs: 20
      batch_size: 12
      lr: 1.0e-4
      lr_milestones: [15]
      lr_gamma: 0.1
      num_workers: 2
      max_steps_per_epoch: null
      log_every: 50
      disp_image_every: 1000
      checkpoint_every: 1000
  scdepth:
    height: 256
    width: 832
    train: {max_steps_per_epoch: null}
