# Smoke profile: the synthetic sequences are 60-140 frames long (tens of metres), so the report's t_err / r_err
# use short segments (KITTI's 100-800 m would leave them null), and the gate is looser: a late map
# initialisation costs a larger share of a short sequence, and t_err over a few metres says little about a
# trajectory's usefulness, so it is reported but does not drop anything. Segments keep PPnet's 21 frames.
trajectories:
  quality:
    min_coverage: 0.3
    max_t_err_pct: null
    metrics_segment_lengths: [2, 5, 10, 20]
    metrics_step_size: 2
    exclude: ["01", "08", "14", "21"]   # the paper's list: the simulated engine fails on 01 and 08
  # The simulated engine: ORB-SLAM3 cannot extract features from 32x96 frames (ORB-SLAM keeps 19 pixels of every
  # border); the engine is tested on its own (tests/test_slam.py). The orb_vocabulary stage still runs its real
  # code, on a tiny tree (k=4, L=2) of every 10th frame of two sequences: a fraction of a second.
  sources:
    orbslam2_paired: {path: data/synthetic/orbslam2, run: {engine: simulated}}
    orbslam2_unpaired: {path: data/synthetic/orbslam2, run: {engine: simulated}}
  orbslam3:
    build: {sequences: ["00", "02"], frame_step: 10, k: 4, L: 2}
