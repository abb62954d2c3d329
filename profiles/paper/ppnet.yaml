# Paper profile: real KITTI poses (ground truth 00-08, ORB-SLAM2 on 00/02-07 and 11-13/15-20), about 18k training
# windows for the ground-truth setup. One epoch (batch 64) takes about 0.6-1 s on 2 CPU cores, so 300 epochs take
# 3-5 minutes per variant (bench/ppnet_speed.py measures it); the validation loss still improves slowly at 300.
# The paper's PPnet as the authors released it: inputs the centred poses as they are, heads the next pose itself
# (ppnet.model.input_norm / residual: none, features: poses), eq. 2, Adam at lr 1e-3. The default profile's
# step-normalised, constant-velocity-residual form reading frame-to-frame motions is not the paper's;
# docs/performance.md ("PPnet on real KITTI") compares them.
ppnet:
  model:
    input_norm: none
    residual: none
    features: poses
  train:
    epochs: 300
    batch_size: 64
    lr: 0.001
    lr_schedule: constant
