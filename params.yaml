# MotionHint pipeline parameters: the default profile (embedded synthetic benchmark, about an hour on 2 CPU cores).
# Every stage reads its own section; unknown keys and wrong types are errors.
# Profiles: `motionhint profile smoke|default|paper` rewrites this file (see profiles/).

seed: 0
device: auto            # auto (CUDA when present) | cpu | cuda | cuda:N
num_threads: 0          # torch intra-op threads; 0 = torch's default

# The dataset every training and evaluation stage reads (KITTI odometry layout).
# The embedded default is rendered by `synthesize`; for real KITTI set root to your download
# (the folder holding sequences/ and poses/).
dataset:
  root: data/synthetic
  train_sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08"]
  test_sequences: ["09", "10"]

# ---- synthesize: the embedded synthetic KITTI benchmark --------------------------------------------------------
synthesize:
  out: data/synthetic

# ---- import_trajectories: SLAM outputs -> per-frame trajectories ------------------------------------------------
trajectories:
  out: data/trajectories
  sources:
    orbslam2_paired:
      path: data/synthetic/orbslam2
      pattern: "{seq}/KeyFrameTrajectory.txt"
      format: tum
      dataset: data/synthetic
      sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08"]
    orbslam2_unpaired:
      path: data/synthetic/orbslam2
      pattern: "{seq}/KeyFrameTrajectory.txt"
      format: tum
      dataset: data/synthetic
      sequences: ["11", "12", "13", "14", "15", "16", "17", "18", "19", "20", "21"]
  import: {}            # association, segmentation, interpolation (shared by every source)
  quality: {}           # the quality gate: which sequences are kept, and why the others are dropped

# ---- ppnet: the motion model -----------------------------------------------------------------------------------
ppnet:
  model: {}
  train: {}
  variants:
    ground_truth: {}
    paired: {}
    unpaired: {}
    unpaired_no_centralization: {}
    unpaired_no_scale_aug: {}

# ---- pretrain: the SSM-VO systems -------------------------------------------------------------------------------
pretrain:
  common: {}
  monodepth2: {}
  scdepth: {}

# ---- finetune: MotionHint phase 3, shared settings ----------------------------------------------------------------
finetune: {}

# ---- ablations: one block per fine-tuned row of Tables I-III (each a DVC stage finetune@<name>) ------------------
ablations:
  monodepth2-baseline: {system: monodepth2, ppnet: unpaired, motion_loss: false}
  monodepth2-ground_truth: {system: monodepth2, ppnet: ground_truth}
  monodepth2-paired: {system: monodepth2, ppnet: paired}
  monodepth2-unpaired: {system: monodepth2, ppnet: unpaired}
  monodepth2-no_centralization: {system: monodepth2, ppnet: unpaired_no_centralization}
  monodepth2-no_scale_aug: {system: monodepth2, ppnet: unpaired_no_scale_aug}
  monodepth2-no_uncertainty: {system: monodepth2, ppnet: unpaired, use_uncertainty: false}
  monodepth2-no_threshold: {system: monodepth2, ppnet: unpaired, use_threshold: false}
  monodepth2-no_ppnet: {system: monodepth2, ppnet: unpaired, label_source: ground_truth}
  monodepth2-no_mlra: {system: monodepth2, ppnet: unpaired, mlra: false}
  scdepth-baseline: {system: scdepth, ppnet: unpaired, motion_loss: false}
  scdepth-ground_truth: {system: scdepth, ppnet: ground_truth}
  scdepth-paired: {system: scdepth, ppnet: paired}
  scdepth-unpaired: {system: scdepth, ppnet: unpaired}

# ---- evaluate: KITTI odometry metrics on the test sequences --------------------------------------------------------
evaluate:
  align: 7dof
  segment_lengths: [100, 200, 300, 400, 500, 600, 700, 800]
  step_size: 10

# ---- report: the paper's tables and figures --------------------------------------------------------------------------
report:
  out: reports
  metrics_dir: metrics/eval
  profile: default      # named in the tables' captions (the smoke and paper profiles set their own)
  # rows of each table, in the paper's order (dvc.yaml's report stage lists the same files as deps)
  tables:
    table1: [monodepth2-baseline, monodepth2-ground_truth, monodepth2-paired, monodepth2-unpaired]
    table2: [scdepth-baseline, scdepth-ground_truth, scdepth-paired, scdepth-unpaired]
    table3: [monodepth2-baseline, monodepth2-no_centralization, monodepth2-no_scale_aug, monodepth2-no_uncertainty,
             monodepth2-no_threshold, monodepth2-no_ppnet, monodepth2-no_mlra, monodepth2-unpaired]

# ---- tracking: MLflow ----------------------------------------------------------------------------------------------
tracking:
  experiment: motionhint
  uri: ""               # empty: sqlite:///<repo>/mlflow.db (MLFLOW_TRACKING_URI overrides)
