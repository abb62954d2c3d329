# Study profile: the default profile with every row fine-tuned (and evaluated) with five seeds, 1.5x as
# long, from SSM-VO models pre-trained twice as long (pretrain.yaml), so that the tables' paired verdicts
# (reports/verdict.md, the forest plot) rest on more than three 20-step fine-tunes. Run at these sizes: the
# measured cost is in docs/performance.md ("The study"); the sizing below is what it was chosen from.
#
# Sizes, chosen on cost and on the 3-seed, 20-step study only (never on 09/10 beyond what that study recorded):
# - seeds 5 (the least the verdict asks): the 3-seed study's per-seed paired changes of the summed ATE spread
#   by 34 / 34 / 23 percentage points (sample sd; MonoDepth2 ground truth / paired / unpaired); at 5 seeds the
#   95 % half-width is t(0.975, 4) * sd / sqrt(5) = 1.24 sd, so +-10 points needs sd <= 8 points. At the
#   20-step spread that takes 48 / 48 / 24 seeds (12+ hours); more steps are the cheaper lever if the spread
#   comes from the batch order (each seed averages over 3x as many batches: sd / sqrt(3) -> +-25 / 25 / 17).
# - 30 fine-tune steps (1.5x; 60 were planned: the pre-training ran at 2.5-3.3 / 5.5-7.2 s a step beside the
#   SLAM imports and a SLAM benchmark, and 60 steps would have taken the study well past 2 hours): a step costs 1.61 s (MonoDepth2) /
#   3.23 s (SC-Depth) at batch 4, 64x192, two
#   torch threads, measured under a load of 1.7-2.9 (`nice python bench/motion_overhead.py --system S
#   --height 64 --width 192 --batch 4 --pairs 6`), about 0.7 / 1.4 s on the idle machine the 52-minute
#   3-seed study ran on; each (row, seed) fine-tune + evaluation costs ~56 s besides its steps (inference of
#   the test sequences, start-up; from that study's 9.95 min per extra seed). MLRA's one update after a quarter
#   of the steps, as in the default (8 of 30).
# - Estimated whole study on the idle 2-core machine, `--jobs 2`: 22 min of fixed stages (the default's) + 9 min
#   of longer pre-training + 5 seeds x 16 rows x (56 s + 30 steps) / 2 jobs = ~85 min, + ~10 min of SLAM fed at
#   the camera's rate; on a machine shared with other jobs (a load of 2-3), ~2.3x the training time: run it alone.
finetune:
  seeds: [0, 1, 2, 3, 4]
  train:
    max_steps_per_epoch: 30
  mlra_samples: 32               # MLRA after 32 samples = 8 of the 30 steps of 4 (the default: 5 of 20)
