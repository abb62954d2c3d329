# Paper profile: real KITTI poses (ground truth 00-08, ORB-SLAM2 on 00/02-07 and 11-13/15-20), about 18k training
# windows for the ground-truth setup. One epoch (batch 64) takes about 0.6-1 s on 2 CPU cores, so 300 epochs take
# 3-5 minutes per variant (bench/ppnet_speed.py measures it); the validation loss still improves slowly at 300.
ppnet:
  train:
    epochs: 300
    batch_size: 64
