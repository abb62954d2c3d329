# Smoke profile: each of the 14 fine-tunes takes a few seconds: two steps of two samples, the pose-network-only
# Pose Manager fill, MLRA after the first step. Enough to exercise every row's code path (the sequences of the
# smoke data set are 60-140 frames long, so targets past frame 20 exist and get motion labels).
finetune:
  train:
    epochs: 1
    max_steps_per_epoch: 2
    batch_size: 2
    lr: 2.0e-5
    checkpoint_every: 0
  cache: true
  fill: pose
  predict_batch: 32
  mlra_samples: 2
