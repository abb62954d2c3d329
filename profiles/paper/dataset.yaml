# Paper profile: the authors' training samples and cameras (docs/paper-profile.md cites each).
# split_file: MonoDepth2's odometry split, splits/odom/train_files.txt (the list the MotionHint authors' trainer reads:
# 36,671 samples of 00-08, left and right cameras, with val_files.txt's frames held out). Copy MonoDepth2's or
# MotionHint's splits/odom/ folder to data/splits/odom/, or point the key at your copy
# (dvc exp run -S dataset.split_file=/path/to/splits/odom/train_files.txt).
# intrinsics: MonoDepth2's fixed normalised K (0.58, 1.92, 0.5, 0.5) for MonoDepth2, as its published models were
# trained; each sequence's calib.txt (P2, P3) for SC-Depth, as SC-SfMLearner's KITTI odometry loader reads it.
dataset:
  split_file: data/splits/odom/train_files.txt
  intrinsics: {monodepth2: monodepth2, scdepth: calib}
