# Smoke profile: the test sequences are a few dozen frames long, far shorter than KITTI's 100-800 m segments,
# so t_err / r_err use short segments and a dense stride (with KITTI's lengths they would be null: no segment).
evaluate:
  segment_lengths: [2, 5, 10, 20]
  step_size: 2
