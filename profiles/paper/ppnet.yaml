# Paper profile: real KITTI poses (ground truth 00-08, ORB-SLAM2 on 00/02-07 and 11-13/15-20). PPnet is tiny; on
# 2 CPU cores one epoch of the ground-truth setup (about 18k windows, batch 64) takes about a second, so 300
# epochs take minutes (bench/ppnet_speed.py measures it).
ppnet:
  train:
    epochs: 300
