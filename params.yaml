# MotionHint pipeline parameters: the default profile (embedded synthetic benchmark, within an hour on 2 CPU cores).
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
  # -- the training samples and the camera matrices (the paper profile sets both; docs/paper-profile.md) --
  split_file: null        # MonoDepth2's <folder> <frame> <side> list (both cameras); null: every frame of camera 2
  intrinsics: null        # calib | monodepth2 | {monodepth2: ..., scdepth: ...}; null: each sequence's calib.txt
  # -- end of the training samples and camera matrices --

# ---- synthesize: the embedded synthetic KITTI benchmark --------------------------------------------------------
synthesize:
  out: data/synthetic
  preview: reports/figures/synthetic_preview.png
  sequences: 22            # 00..21 (KITTI's frame counts and character: urban, highway, residential, ...)
  height: 192              # rendered size; the training stages resize (ORB-SLAM3 loses
  width: 640               # track within tens of frames at 96x320 and tracks at 192x640, docs/performance.md)
  size_multiple: 32        # height and width must be multiples of this (2 allows KITTI's 370x1226)
  frame_scale: 0.1         # frames = KITTI's count x frame_scale, clipped to [min_frames, max_frames]
  min_frames: 150
  max_frames: 420
  frames: 0                # > 0: every sequence gets exactly this many frames
  min_length_m: {"09": 850.0, "10": 850.0}   # drive on (up to extend_factor x the frames) until the path is this long
  extend_factor: 8.0       # 09/10 reach 850 m: every KITTI segment length 100-800 m is evaluated on them
  stereo: false            # also render image_3 (0.54 m to the right)
  depth: true              # depth_2/NNNNNN.png, uint16 millimetres
  depth_sequences: ["09", "10"]   # written for these only (empty: all): the depth metrics of dataset.test_sequences
  png_compression: 1
  workers: 1               # processes rendering and PNG-encoding frames (1: the stage's own; 0: one per core; the frames are the same)
  vehicle: {}              # kinematic bicycle model, controller, driver errors, suspension, road surface (motionhint.synthetic.motion)
  world: {}                # densities of the procedural world (motionhint.synthetic.scene)
  render: {}               # ray casting and texture settings (motionhint.synthetic.render)
  orbslam2:                # the error model of the simulated monocular ORB-SLAM2 keyframe trajectories
    bad_sequences: ["01", "08", "14", "21"]   # high drift, like the runs the paper dropped
    bad_factor: 10.0

# ---- import_trajectories: SLAM outputs -> per-frame trajectories ------------------------------------------------
trajectories:
  out: data/trajectories
  sources:
    orbslam2_paired:
      path: data/orb_vocabulary   # engine orbslam3: the orb_vocabulary stage's folder (its vocabulary)
      pattern: "{seq}/KeyFrameTrajectory.txt"
      format: tum
      dataset: data/synthetic
      sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08"]
      run: {engine: orbslam3}     # real ORB-SLAM3 on the rendered frames (simulated: path data/synthetic/orbslam2)
    orbslam2_unpaired:
      path: data/orb_vocabulary
      pattern: "{seq}/KeyFrameTrajectory.txt"
      format: tum
      dataset: data/synthetic
      sequences: ["11", "12", "13", "14", "15", "16", "17", "18", "19", "20", "21"]
      run: {engine: orbslam3}
  # A source may also name a SLAM executable to run first (ORB-SLAM2's mono_kitti contract: argv = vocabulary
  # settings sequence_dir, writes KeyFrameTrajectory.txt in its working folder), e.g.
  #   run: {executable: /opt/ORB_SLAM2/Examples/Monocular/mono_kitti, vocabulary: /opt/ORB_SLAM2/Vocabulary/ORBvoc.txt,
  #         settings: {"00": KITTI00-02.yaml, ...}, timeout_s: 7200}
  # Its outputs are kept under <out>/<source>/raw/; `path` is then not read (point it at the SLAM installation,
  # so that DVC reruns the import when the executable changes).
  # ---- the orbslam3 engine ----
  # run: {engine: orbslam3} runs monocular ORB-SLAM3 (pip install ".[orbslam3]", GPL-3.0) over the source's
  # image_2 frames; its KeyFrameTrajectory.txt (every map), CameraTrajectory.txt and run.json go to
  # <out>/<source>/raw/NN/ and are imported as a user's files. run: {engine: simulated} reads the simulated
  # ORB-SLAM2 files of the synthesize stage instead (`path: data/synthetic/orbslam2`). An orbslam3 source's `path`
  # is the orb_vocabulary stage's folder (vocabulary.json names the vocabulary it loads).
  orbslam3:
    vocabulary: ""                  # the official ORBvoc.txt (the orb_vocabulary stage then builds nothing)
    vocabulary_dir: data/orb_vocabulary
    build:                          # the orb_vocabulary stage: ORB descriptors of training frames only
      dataset: data/synthetic
      sequences: ["00", "02", "05", "08"]   # never 09 / 10 (refused)
      frame_step: 4
      k: 10                         # branches
      L: 6                          # levels: ORB-SLAM matches features by the node 4 levels above the words, so
                                    # L <= 4 leaves it the root and tracking collapses (docs/performance.md)
      seed: 0
      max_iterations: 10
    orb:                            # ORB-SLAM's KITTI settings at 1241x376; a smaller image keeps only the
      n_features: 2000              # pyramid levels at least min_level_pixels high (192x640: 5) and gets
      scale_factor: 1.2             # n_features x (pixels / 1241x376) ^ feature_exponent features
      n_levels: 8
      ini_th_fast: 20
      min_th_fast: 7
      min_level_pixels: 80
      feature_exponent: 0.0         # 0.5 (1026 at 192x640) tracked 76 % of 00-08's frames, 0 (2000) 87 %
    relocalisation_frames: 5        # frames spent relocalising in a lost map before a new one (null: ORB-SLAM3's
                                    # 3 s of image time, 30 frames at 10 Hz; it seldom relocalises on these drives)
    pace: 1.0                       # frames fed at the camera's rate (times.txt), as ORB-SLAM's mono_kitti does, so
                                    # that its mapping thread keeps up (null: as fast as it tracks; docs/performance.md)
    progress: true
  import:               # association, segmentation, interpolation (shared by every source)
    stamp_tolerance_s: 0.01         # a timestamp belongs to the nearest times.txt frame within this (s)
    max_gap_frames: 20              # split where consecutive poses are more than this many frames apart
    jump_factor: 4.0                # split at a step unlike the motion on both its sides (a new map's origin)
    scale_ratio: 4.0                # split where the step length changes abruptly by more than this factor
    max_rotation_deg_per_frame: 8.0   # split where the camera turns faster than this
    window: 5                       # keyframe steps on each side for the local medians
    min_speed_fraction: 0.25        # jumps are measured against at least this x the median step (stand-stills)
  quality:              # the quality gate: which sequences are kept, and why the others are dropped
    min_segment_frames: 21          # PPnet's window: 20 input poses + the target
    min_coverage: 0.5               # fraction of a sequence's frames in kept segments
    max_t_err_pct: 25.0             # per-segment 7-DoF t_err, where the dataset has ground truth (poses/NN.txt)
    max_unmatched_fraction: 0.05    # timestamps that match no frame of times.txt
    # sequences left out whatever their trajectories ("NN" or "source/NN"). None here: ORB-SLAM3's failures on the
    # benchmark are the gate's to find, as a user's SLAM's would be. The paper left out 01, 08, 14, 21 after
    # seeing its ORB-SLAM2 runs fail there; the paper and smoke profiles (and the simulated engine, whose
    # statistical model fails on 01 and 08) keep that list (README, "The simulated engine back").
    exclude: []
    allow_missing: false            # a listed sequence without its file is an error (true: a reported drop)
    min_kept_sequences: 1
    metrics_segment_lengths: [100, 200, 300, 400, 500, 600, 700, 800]   # report's t_err / r_err (m)
    metrics_step_size: 10

# ---- ppnet: the motion model -----------------------------------------------------------------------------------
ppnet:
  model:
    seq_len: 20                 # the authors' released shape (state dicts load as they are): 20 poses, LSTM 6 -> 8,
    hidden: 8                   # one layer
    layers: 1
    input_norm: step            # step: each window's translations divided by its mean step length s, the predicted
                                # translation x s, its variance x s^2 (scale-invariant; none = the paper's form)
    residual: constant_velocity # the heads correct the constant-velocity pose (none = the paper's form;
                                # constant_velocity_local: the correction in the predicted camera's own frame)
    features: steps             # the LSTM reads the window's frame-to-frame motions (poses = the paper's form)
                                # Real KITTI 00-08, next-pose error on the validation blocks (constant velocity
                                # 0.0161 m; docs/performance.md "PPnet on real KITTI"): after 40 epochs step alone
                                # 0.071 m, step + residual 0.0140 m; 600 epochs 0.0134 m, with steps 0.0125 m
  train:
    epochs: 2000                # ~14k Adam steps of 256 on the ~1.8k default windows: 0.052 s of CPU per epoch on
                                # 1.7k windows (the former paper form at batch 64: 0.080 s), i.e. ~103 s against ~96 s
                                # for the former 1200 epochs. On real 00-08 the validation error still fell from
                                # 10.5k steps (0.01368 m) to 21k (0.01350 m) and 42k (0.01337 m)
    batch_size: 256             # with lr 3e-3: the validation error of batch 64 / lr 1e-3 (0.01369 m) at 1/4 the steps
    lr: 0.003
    lr_schedule: cosine         # constant | cosine (lr -> lr * lr_final over the epochs)
    lr_final: 0.01
    mirror: false               # reflect a random half of the training windows left-right each epoch (real 00-08:
                                # no gain on validation, 0.01367 against 0.01368 m at 150 epochs)
    betas: [0.9, 0.999]
    gamma: 0.1                  # eq. 2: weight of the log-variance term
    k: 0.5                      # eq. 2: power of the residual term
    val_every: 10               # validation = every 10th contiguous block of windows
    val_block: 250              # windows per block
    threshold: 0.825            # confidence 1000^(-1000 u) above which a prediction passes
    eval_scales: [0.5, 2.0]     # test windows also scaled by these factors (relative to the training scale)
    auto_systems: [monodepth2, scdepth]   # scale_range auto covers the steps these systems predict
    figure_sequence: "09"
    progress: true
    threads: 1                  # torch threads while training: the tiny LSTM runs ~4x faster on one than on two
  # setup: where the training poses come from (ground_truth = dataset.root poses; else data/trajectories/<source>);
  # sequences a source lacks (dropped by the quality gate) are skipped with a warning.
  # scale_range: [lo, hi] or auto (= [0.5 min_s r_s, 2 max_s r_s], r_s = SSM-VO step / training-pose step).
  variants:
    ground_truth:
      setup: [{source: ground_truth, sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08"]}]
      centralize: true
      scale_augmentation: true
      scale_range: auto
    paired:
      setup: [{source: orbslam2_paired, sequences: ["00", "02", "03", "04", "05", "06", "07"]}]
      centralize: true
      scale_augmentation: true
      scale_range: auto
    unpaired:
      setup: [{source: orbslam2_unpaired, sequences: ["11", "12", "13", "15", "16", "17", "18", "19", "20"]}]
      centralize: true
      scale_augmentation: true
      scale_range: auto
    unpaired_no_centralization:
      setup: [{source: orbslam2_unpaired, sequences: ["11", "12", "13", "15", "16", "17", "18", "19", "20"]}]
      centralize: false
      scale_augmentation: true
      scale_range: auto
    unpaired_no_scale_aug:
      setup: [{source: orbslam2_unpaired, sequences: ["11", "12", "13", "15", "16", "17", "18", "19", "20"]}]
      centralize: true
      scale_augmentation: false
      scale_range: auto

# ---- pretrain: the SSM-VO systems -------------------------------------------------------------------------------
pretrain:
  # Sized for the default pipeline (within an hour on 2 CPU cores): 6-7 minutes per system from scratch on an
  # idle machine (13-15 minutes on a shared one, docs/performance.md).
  # 64x192 keeps KITTI's 3.3:1 aspect at 40% of the pixels of the rendered 96x320 frames (64 is the least
  # height the stride-32 encoders take). Measured on the default benchmark (2255 training samples): both
  # systems learn depth within 250 steps of 8 (abs_rel ~0.18 against 0.50 for a constant depth), but
  # MonoDepth2's ego-motion needs more: at 250 steps its t_err on 09 is 15% (a straight line: 20%), at 500
  # steps 9%. So MonoDepth2 gets 2 x 200 steps of 8 (3200 samples, ~8 min at 6-7 samples/s) and SC-Depth,
  # which costs twice as much per sample (bench/train_throughput.py), 2 x 100 steps (~9 min).
  # profiles/paper/pretrain.yaml restores the authors' settings (640x192, batch 12, 20 epochs, lr x0.1 at
  # epoch 15; SC-Depth 832x256).
  common:
    height: 64                  # training and inference resolution (multiple of 32, >= 64)
    width: 192
    augment: true               # MonoDepth2's flips and colour jitter (p = 0.5 each)
    cache: memory               # false | true (per loader worker) | memory (every resized frame, decoded once)
    inference_batch_size: 16
    step_stride: 2              # median_step_m samples the motions k -> k+1 for k = 0, 2, 4, ... of every
                                # training sequence
    init_epochs: null           # epochs of a system started from init_from (null: train.epochs; 0: import only)
    train:
      epochs: 2
      batch_size: 8
      lr: 1.0e-4
      lr_milestones: []         # epochs at which lr *= lr_gamma
      lr_gamma: 0.1
      weight_decay: 0.0
      num_workers: 1            # the frames come from the in-memory cache: one worker keeps up
      max_steps_per_epoch: 200  # optimizer steps per epoch (null: the whole training set)
      log_every: 10
      disp_image_every: 50
      grad_clip: 0.0
      checkpoint_every: 50      # steps between resume checkpoints (and at every epoch's end)
  monodepth2:
    init_from: ""               # a published checkpoint folder to start from ("" = from scratch)
    model: {}                   # SystemConfig overrides (motionhint.ssmvo.systems)
    train: {}                   # overrides of pretrain.common.train
  scdepth:
    init_from: ""
    model: {}
    train: {max_steps_per_epoch: 100}

# ---- finetune: MotionHint phase 3, shared settings ----------------------------------------------------------------
finetune:
  # Every row of Tables I-III uses these settings, the same pre-trained model and the same seed, so rows differ
  # only in their ablations block. The default is sized for the ~32-minute pipeline on 2 CPU cores (two stages at
  # a time): 16 fine-tunes of 70-95 s each (20 steps, test-sequence inference; the fill is its own stage). The
  # paper's lr 1e-7 suits 20 epochs (~33k steps) on a converged published model; with 20 steps it would leave the
  # model unchanged and every row equal to the baseline. lr 5e-5 (half the pre-training rate) lets 20 Adam steps move the
  # networks measurably (lr x steps = 1e-3, a third of the paper's 3.3e-3) while refining rather than
  # re-training the pre-trained model. profiles/paper/finetune.yaml restores the authors' settings.
  train:                          # the shared trainer's keys, as in pretrain.common.train (seed: the top-level one)
    epochs: 1
    max_steps_per_epoch: 20       # optimizer steps per epoch (null: the whole training set)
    batch_size: 4
    lr: 5.0e-5
    lr_milestones: []             # epochs at which lr *= lr_gamma
    lr_gamma: 0.1
    weight_decay: 0.0
    grad_clip: 0.0
    num_workers: 0
    log_every: 1
    checkpoint_every: 0           # steps between resume checkpoints (0: end of epoch; models/.resume/finetune-*/)
    disp_image_every: 0
  baseline_train: {}              # train keys overriding the above for the baseline rows (motion_loss: false);
                                  # the paper's baseline trains ~80 epochs (profiles/paper/finetune.yaml)
  augment: true                   # flips + colour jitter (flipped motions are mirrored back in the Pose Manager)
  cache: true                     # decode a frame when a sample first needs it (20 steps touch few frames)
  fill: pose                      # Pose Manager fill (stage fill@<system>, shared by the system's rows): pose
                                  # (pose network over every frame pair, cheap) | forward (full forward pass,
                                  # entries carry their loss: the authors', slower)
  unlabelled: keep                # samples without a label keep their original loss | skip (the paper)
  predict_batch: 16               # batch of the fill pass and of the test-sequence inference
  depth_stride: 5                 # test-sequence depth maps of every 5th frame (trajectories: every frame)
  mlra_samples: 20                # MLRA period in training samples: after 5 of the 20 steps (paper: 1250)
  mlra_mode: once                 # once (the paper's text) | periodic (the authors' scripts: lambda rule every period)
  mlra_lambda: 1.0                # lambda in epoch e: max(mlra_lambda + mlra_lambda_slope * e, mlra_lambda_end)
  mlra_lambda_slope: 0.0          # (authors' scripts: 1, -1, -2)
  mlra_lambda_end: null           # null: no floor
  mlra_normalise: true            # rescale the weights to sum 1 after each update (the authors' code does not)
  mlra_initial: [0.5, 0.5]
  seeds: null                     # fine-tuning seeds of every row (null: [seed]); several: models/finetune/<row>/ is
                                  # the first seed's, seed-<s>/ the others'; the reports show mean +- std (study: 3)

# ---- ablations: one block per fine-tuned row of Tables I-III (each a DVC stage finetune@<name>) ------------------
ablations:
  # keys: system, ppnet (variant), motion_loss (false = baseline), use_uncertainty (false: c = 1),
  # use_threshold (false: keep every label, weighted by c), label_source (ppnet | ground_truth: w/o PPnet |
  # constant_velocity: the previous predicted motion, confidence 1, ppnet none), mlra (false: w1 = w2 = 1),
  # threshold on the confidence (0.825 ground truth / unpaired, 0.85 paired)
  # ppnet: none where the row loads no PPnet (baselines, w/o PPnet, cv_hint; the stage refuses any other value):
  # its dvc.yaml dep is then the unchanging marker models/ppnet/none, so a retrained PPnet reruns only its users
  monodepth2-baseline: {system: monodepth2, ppnet: none, motion_loss: false}
  monodepth2-ground_truth: {system: monodepth2, ppnet: ground_truth, threshold: 0.825}
  monodepth2-paired: {system: monodepth2, ppnet: paired, threshold: 0.85}
  monodepth2-unpaired: {system: monodepth2, ppnet: unpaired, threshold: 0.825}
  monodepth2-no_centralization: {system: monodepth2, ppnet: unpaired_no_centralization, threshold: 0.825}
  monodepth2-no_scale_aug: {system: monodepth2, ppnet: unpaired_no_scale_aug, threshold: 0.825}
  monodepth2-no_uncertainty: {system: monodepth2, ppnet: unpaired, use_uncertainty: false, threshold: 0.825}
  monodepth2-no_threshold: {system: monodepth2, ppnet: unpaired, use_threshold: false, threshold: 0.825}
  monodepth2-no_ppnet: {system: monodepth2, ppnet: none, label_source: ground_truth, threshold: 0.825}
  monodepth2-no_mlra: {system: monodepth2, ppnet: unpaired, mlra: false, threshold: 0.825}
  scdepth-baseline: {system: scdepth, ppnet: none, motion_loss: false}
  scdepth-ground_truth: {system: scdepth, ppnet: ground_truth, threshold: 0.825}
  scdepth-paired: {system: scdepth, ppnet: paired, threshold: 0.85}
  scdepth-unpaired: {system: scdepth, ppnet: unpaired, threshold: 0.825}
  # beyond the paper: a constant-velocity hint in place of PPnet (what PPnet adds over the simplest motion model)
  monodepth2-cv_hint: {system: monodepth2, ppnet: none, label_source: constant_velocity}
  scdepth-cv_hint: {system: scdepth, ppnet: none, label_source: constant_velocity}

# ---- evaluate: KITTI odometry metrics on the test sequences --------------------------------------------------------
evaluate:
  align: 7dof           # none | scale | 6dof | 7dof (Umeyama with scale, as the MotionHint and SC-Depth authors)
  segment_lengths: [100, 200, 300, 400, 500, 600, 700, 800]   # metres of ground-truth path (KITTI's lengths)
  step_size: 10         # stride of segment start frames
  depth:                # where the model wrote depth/NN.npz and the dataset has depth (Eigen / MonoDepth2 metrics)
    min_depth: 0.001
    max_depth: 80.0
    median_scaling: true

# ---- report: the paper's tables and figures --------------------------------------------------------------------------
report:
  out: reports
  metrics_dir: metrics/eval
  finetune_metrics_dir: metrics/finetune   # the rows' fine-tune records: the label diagnostics under each table
  profile: default      # named in the tables' captions (the smoke and paper profiles set their own)
  # rows of each table, in the paper's order (dvc.yaml's report stage lists the same files as deps); a row the
  # paper does not have (the cv_hint rows) is shown after the paper's, marked as an addition and not ranked
  tables:
    table1: [monodepth2-baseline, monodepth2-ground_truth, monodepth2-paired, monodepth2-unpaired]
    table2: [scdepth-baseline, scdepth-ground_truth, scdepth-paired, scdepth-unpaired, scdepth-cv_hint]
    table3: [monodepth2-baseline, monodepth2-no_centralization, monodepth2-no_scale_aug, monodepth2-no_uncertainty,
             monodepth2-no_threshold, monodepth2-no_ppnet, monodepth2-no_mlra, monodepth2-unpaired,
             monodepth2-cv_hint]

# ---- tracking: MLflow ----------------------------------------------------------------------------------------------
tracking:
  experiment: motionhint
  uri: ""               # empty: sqlite:///<repo>/mlflow.db (MLFLOW_TRACKING_URI overrides)
