# Paper profile: the published training settings (MonoDepth2: 640x192, Adam 1e-4, batch 12, 20 epochs, lr x0.1
# from the 15th epoch; SC-Depth at 832x256). With pretrain.<system>.init_from set (the README's real-KITTI
# recipe) the published model is imported unchanged and fine-tuned directly, as the authors do; without it the
# system is trained from scratch with these settings. Real KITTI frames are decoded on demand (an in-memory
# cache of the ~20k resized training frames would need ~8 GB).
pretrain:
  common:
    height: 192
    width: 640
    cache: false
    inference_batch_size: 16
    step_stride: 10
    init_epochs: 0              # with init_from: import the published weights unchanged (no training steps)
    train:
      epochs: 20
      batch_size: 12
      lr: 1.0e-4
      lr_milestones: [14]       # StepLR(15) stepped at the start of every epoch: x0.1 from the 15th epoch on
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
