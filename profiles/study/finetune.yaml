# Study profile: the default profile with every row fine-tuned (and evaluated) with five seeds of the default's
# 20 steps, from SSM-VO models pre-trained twice as long (pretrain.yaml), so that the tables' paired verdicts
# (reports/verdict.md, the forest plot) rest on more than three 20-step fine-tunes. Run at these sizes: the
# measured cost is in docs/performance.md ("The study"); the sizing below is what it was chosen from.
#
# Sizes, chosen on cost and on the 3-seed, 20-step study only (never on 09/10 beyond what that study recorded):
# - seeds 5 (the least the verdict asks): the 3-seed study's per-seed paired changes of the summed ATE spread
#   by 34 / 34 / 23 percentage points (sample sd; MonoDepth2 ground truth / paired / unpaired); at 5 seeds the
#   95 % half-width is t(0.975, 4) * sd / sqrt(5) = 1.24 sd, so +-10 points needs sd <= 8 points. At the
#   20-step spread that takes 48 / 48 / 24 seeds (12+ hours); more steps are the cheaper lever if the spread
#   comes from the batch order (each seed averages over 3x as many batches: sd / sqrt(3) -> +-25 / 25 / 17).
# - 20 fine-tune steps, the default's (60 were planned, then 30: the pre-training ran at 2.5-4.3 / 5.5-9.1 s a
#   step beside the SLAM imports, a SLAM benchmark and the test suite, and longer fine-tunes would have taken the
#   study past the 2 hours this machine had for it; more steps are the lever left, see docs/performance.md):
#   a step costs 1.61 s (MonoDepth2) / 3.23 s (SC-Depth) at batch 4, 64x192, two
#   torch threads, measured under a load of 1.7-2.9 (`nice python bench/motion_overhead.py --system S
#   --height 64 --width 192 --batch 4 --pairs 6`), about 0.7 / 1.4 s on the idle machine the 52-minute
#   3-seed study ran on; each (row, seed) fine-tune + evaluation costs ~56 s besides its steps (inference of
#   the test sequences, start-up; from that study's 9.95 min per extra seed). MLRA's one update after a quarter
#   of the steps, as in the default (5 of 20).
# - Estimated whole study on the idle 2-core machine, `--jobs 2`: 22 min of fixed stages (the default's) + 9 min
#   of longer pre-training + 5 seeds x 16 rows x (56 s + 20 steps) / 2 jobs = ~75 min, + ~10 min of SLAM fed at
#   the camera's rate; on a machine shared with other jobs (a load of 2-3), ~2.3x the training time: run it alone.
finetune:
  seeds: [0, 1, 2, 3, 4]
