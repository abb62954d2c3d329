# Study profile: pre-training twice as long as the default (MonoDepth2 4 x 200 steps of 8, SC-Depth 4 x 100),
# so that the SSM-VO's own frame-to-frame error (25-33 % after scale alignment with the default's 2 epochs,
# `pred_t_rel` in metrics/finetune/<row>.json) can fall and the pseudo labels have more to correct.
# Cost: a pre-training step of 8 samples takes 2.80 s (MonoDepth2) / 4.38 s (SC-Depth) under a load of 3
# (`nice python bench/train_throughput.py --systems monodepth2,scdepth --sizes 64x192 --batch 8 --workers 1
# --warmup 2 --steps 6 --bare-steps 1`: 2.86 / 1.83 samples/s), 6-7 / ~3.3 samples/s idle: the extra 400 / 200
# steps cost ~8 / ~9 min idle, run side by side (~9 min of the study's wall time), ~2.3x that when shared.
pretrain:
  common:
    train:
      epochs: 4
