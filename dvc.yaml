# The MotionHint DAG. Stage commands are thin scripts over the library (src/motionhint).
# Every stage reads params.yaml; `dvc exp run -S key=value` changes one value for one experiment.
stages:
  synthesize:
    cmd: python stages/synthesize.py
    deps:
      - stages/synthesize.py
      - src/motionhint/stage.py
      - src/motionhint/shared_params.py
      - src/motionhint/synthetic/benchmark.py
      - src/motionhint/synthetic/motion.py
      - src/motionhint/synthetic/orbslam_sim.py
      - src/motionhint/synthetic/params.py
      - src/motionhint/synthetic/render.py
      - src/motionhint/synthetic/shading.py
      - src/motionhint/synthetic/textures.py
      - src/motionhint/synthetic/raster.py
      - src/motionhint/synthetic/roads.py
      - src/motionhint/synthetic/layout.py
      - src/motionhint/synthetic/ground.py
      - src/motionhint/synthetic/scene.py
      - src/motionhint/kitti.py
      - src/motionhint/trajectory.py
      - src/motionhint/geometry.py
      - src/motionhint/config.py
      - src/motionhint/fileio.py
    params:
      - seed
      - synthesize
    outs:
      - data/synthetic
      - reports/figures/synthetic_preview.png:
          cache: false

  # The orbslam3 engine's vocabulary (a DBoW2 tree of training frames' ORB descriptors); builds nothing where
  # trajectories.orbslam3.vocabulary names the official ORBvoc.txt or build.sequences is empty (smoke).
  orb_vocabulary:
    cmd: python stages/orb_vocabulary.py
    deps:
      - stages/orb_vocabulary.py
      - src/motionhint/stage.py
      - src/motionhint/slam/__init__.py
      - src/motionhint/slam/params.py
      - src/motionhint/slam/vocabulary.py
      - src/motionhint/slam/vocabulary_io.py
      - src/motionhint/slam/orbslam3.py
      - src/motionhint/kitti.py
      - src/motionhint/trajectory.py
      - src/motionhint/geometry.py
      - src/motionhint/config.py
      - src/motionhint/fileio.py
      - ${trajectories.orbslam3.build.dataset}
    params:                   # the whole section: the stage reads it whole (tests/test_e2e.py checks the keys)
      - trajectories.orbslam3
    outs:
      - ${trajectories.orbslam3.vocabulary_dir}

  import_trajectories:
    foreach: ${trajectories.sources}
    do:
      cmd: python stages/import_trajectories.py --source ${key}
      deps:
        - stages/import_trajectories.py
        - src/motionhint/stage.py
        - src/motionhint/importer/params.py
        - src/motionhint/importer/segments.py
        - src/motionhint/importer/quality.py
        - src/motionhint/importer/files.py
        - src/motionhint/slam/__init__.py
        - src/motionhint/slam/params.py
        - src/motionhint/slam/orbslam3.py
        - src/motionhint/trajectory.py
        - src/motionhint/geometry.py
        - src/motionhint/kitti.py
        - src/motionhint/evaluation/odometry.py
        - src/motionhint/config.py
        - src/motionhint/fileio.py
        - ${item.path}
        - ${item.dataset}
      params:
        - trajectories.out
        - trajectories.sources.${key}
        - trajectories.import
        - trajectories.quality
        - trajectories.orbslam3
      outs:
        - data/trajectories/${key}

  pretrain:
    foreach: [monodepth2, scdepth]
    do:
      cmd: python stages/pretrain.py --system ${item}
      deps:
        - stages/pretrain.py
        - src/motionhint/stage.py
        - src/motionhint/shared_params.py
        - src/motionhint/ssmvo
        - src/motionhint/splits.py
        - src/motionhint/kitti.py
        - src/motionhint/evaluation/depth.py
        - src/motionhint/trajectory.py
        - src/motionhint/geometry.py
        - src/motionhint/config.py
        - src/motionhint/optim.py
        - src/motionhint/fileio.py
        - src/motionhint/runtime.py
        - ${dataset.root}
      params:
        - seed
        - device
        - num_threads
        - dataset
        - pretrain.common
        - pretrain.${item}
      outs:
        - models/pretrain/${item}
      metrics:
        - metrics/pretrain/${item}.json:
            cache: false

  # One entry per variant of params ppnet.variants (tests/test_dag.py checks that both agree): t1, t2 are the
  # trajectory folders its setup trains on, taken from the setup itself (so `-S ppnet.variants.<v>.setup=...`
  # moves them); a one-source setup repeats it, the ground-truth setup names ${dataset.root} (every variant's dep:
  # the test sequences' poses). A variant depends on no other import: swapping one source reruns its branch only.
  ppnet:
    foreach:
      ground_truth: {t1: "${dataset.root}", t2: "${dataset.root}"}
      paired: {t1: "data/trajectories/${ppnet.variants.paired.setup[0].source}",
               t2: "data/trajectories/${ppnet.variants.paired.setup[0].source}"}
      unpaired: {t1: "data/trajectories/${ppnet.variants.unpaired.setup[0].source}",
                 t2: "data/trajectories/${ppnet.variants.unpaired.setup[0].source}"}
      unpaired_no_centralization: {t1: "data/trajectories/${ppnet.variants.unpaired_no_centralization.setup[0].source}",
                                   t2: "data/trajectories/${ppnet.variants.unpaired_no_centralization.setup[0].source}"}
      unpaired_no_scale_aug: {t1: "data/trajectories/${ppnet.variants.unpaired_no_scale_aug.setup[0].source}",
                              t2: "data/trajectories/${ppnet.variants.unpaired_no_scale_aug.setup[0].source}"}
    do:
      cmd: python stages/ppnet.py --variant ${key}
      deps:
        - stages/ppnet.py
        - src/motionhint/stage.py
        - src/motionhint/shared_params.py
        - src/motionhint/ppnet/params.py
        - src/motionhint/ppnet/model.py
        - src/motionhint/ppnet/labels.py
        - src/motionhint/ppnet/windows.py
        - src/motionhint/ppnet/data.py
        - src/motionhint/ppnet/scales.py
        - src/motionhint/ppnet/train.py
        - src/motionhint/ppnet/evaluate.py
        - src/motionhint/ppnet/checkpoints.py
        - src/motionhint/ppnet/variant.py
        - src/motionhint/plots.py
        - src/motionhint/geometry.py
        - src/motionhint/trajectory.py
        - src/motionhint/kitti.py
        - src/motionhint/config.py
        - src/motionhint/optim.py
        - src/motionhint/fileio.py
        - src/motionhint/runtime.py
        - ${item.t1}
        - ${item.t2}
        - ${dataset.root}
        - metrics/pretrain/monodepth2.json
        - metrics/pretrain/scdepth.json
      params:
        - seed
        - dataset.root
        - dataset.test_sequences
        - ppnet.model
        - ppnet.train
        - ppnet.variants.${key}
      outs:
        - models/ppnet/${key}
      metrics:
        - metrics/ppnet/${key}.json:
            cache: false
      plots:
        - reports/figures/ppnet_${key}.png:
            cache: false

  # The Pose Manager fill shared by the motion-loss fine-tunes of a system (the baselines do not read it).
  fill:
    foreach: [monodepth2, scdepth]
    do:
      cmd: python stages/fill.py --system ${item}
      deps:
        - stages/fill.py
        - src/motionhint/stage.py
        - src/motionhint/shared_params.py
        - src/motionhint/finetune/fill.py
        - src/motionhint/finetune/pose_manager.py
        - src/motionhint/finetune/vectors.py
        - src/motionhint/config.py
        - src/motionhint/fileio.py
        - src/motionhint/runtime.py
        - src/motionhint/geometry.py
        - src/motionhint/evaluation/depth.py
        - src/motionhint/kitti.py
        - src/motionhint/trajectory.py
        - src/motionhint/ssmvo/checkpoints.py
        - src/motionhint/ssmvo/data.py
        - src/motionhint/splits.py
        - src/motionhint/ssmvo/inference.py
        - src/motionhint/ssmvo/layers.py
        - src/motionhint/ssmvo/losses.py
        - src/motionhint/ssmvo/networks.py
        - src/motionhint/ssmvo/systems.py
        - models/pretrain/${item}
        - ${dataset.root}
      params:
        - device
        - num_threads
        - dataset.root
        - dataset.train_sequences
        - dataset.split_file              # the split's samples and the camera matrices
        - dataset.intrinsics
        - finetune.fill
        - finetune.predict_batch
      outs:
        - models/fill/${item}

  # models/ppnet/${item.ppnet}: the PPnet whose labels the row uses, or for a row that uses none (ppnet: none: the
  # baselines, w/o PPnet, cv_hint) the git-tracked marker models/ppnet/none that no stage writes; the stage refuses
  # a row whose ppnet disagrees with what it loads. A retrained PPnet reruns only the rows that use it.
  finetune:
    foreach: ${ablations}
    do:
      cmd: python stages/finetune.py --ablation ${key}
      deps:
        - stages/finetune.py
        - src/motionhint/stage.py
        - src/motionhint/shared_params.py
        - src/motionhint/finetune/options.py
        - src/motionhint/finetune/vectors.py
        - src/motionhint/finetune/pose_manager.py
        - src/motionhint/finetune/pseudo_labels.py
        - src/motionhint/finetune/mlra.py
        - src/motionhint/finetune/diagnostics.py
        - src/motionhint/finetune/objective.py
        - src/motionhint/finetune/fill.py
        - src/motionhint/finetune/run.py
        - src/motionhint/finetune/records.py
        - src/motionhint/finetune/files.py
        - src/motionhint/seeds.py
        - src/motionhint/ppnet/model.py
        - src/motionhint/ppnet/labels.py
        - src/motionhint/ppnet/checkpoints.py
        - src/motionhint/ssmvo/checkpoints.py
        - src/motionhint/ssmvo/data.py
        - src/motionhint/ssmvo/distributed.py
        - src/motionhint/ssmvo/inference.py
        - src/motionhint/ssmvo/layers.py
        - src/motionhint/ssmvo/losses.py
        - src/motionhint/ssmvo/networks.py
        - src/motionhint/ssmvo/resume.py
        - src/motionhint/ssmvo/sampling.py
        - src/motionhint/ssmvo/systems.py
        - src/motionhint/ssmvo/train_params.py
        - src/motionhint/ssmvo/trainer.py
        - src/motionhint/splits.py
        - src/motionhint/evaluation/depth.py
        - src/motionhint/geometry.py
        - src/motionhint/kitti.py
        - src/motionhint/trajectory.py
        - src/motionhint/config.py
        - src/motionhint/optim.py
        - src/motionhint/fileio.py
        - src/motionhint/runtime.py
        - models/pretrain/${item.system}
        # read by the rows with a motion loss; a baseline depends on it without reading it (foreach cannot leave
        # a dep out of one item): a new fill reruns the baselines, whose numbers it cannot move
        - models/fill/${item.system}
        - models/ppnet/${item.ppnet}
        - ${dataset.root}
      params:
        - seed
        - device
        - num_threads
        - dataset
        - finetune
        - ablations.${key}
      outs:
        - models/finetune/${key}
      metrics:
        - metrics/finetune/${key}.json:
            cache: false

  evaluate_pretrain:
    foreach: [monodepth2, scdepth]
    do:
      cmd: python stages/evaluate.py --model-dir models/pretrain/${item} --name pretrain-${item}
      deps:
        - stages/evaluate.py
        - src/motionhint/stage.py
        - src/motionhint/shared_params.py
        - src/motionhint/evaluation/odometry.py
        - src/motionhint/evaluation/depth.py
        - src/motionhint/evaluation/params.py
        - src/motionhint/evaluation/records.py
        - src/motionhint/evaluation/files.py
        - src/motionhint/seeds.py
        - src/motionhint/plots.py
        - src/motionhint/trajectory.py
        - src/motionhint/geometry.py
        - src/motionhint/kitti.py
        - src/motionhint/config.py
        - src/motionhint/fileio.py
        - models/pretrain/${item}
        - ${dataset.root}
      params:
        - dataset.root
        - dataset.test_sequences
        - evaluate
      metrics:
        - metrics/eval/pretrain-${item}.json:
            cache: false
      plots:
        - plots/eval/pretrain-${item}:
            cache: false

  evaluate:
    foreach: ${ablations}
    do:
      cmd: python stages/evaluate.py --model-dir models/finetune/${key} --name ${key}
      deps:
        - stages/evaluate.py
        - src/motionhint/stage.py
        - src/motionhint/shared_params.py
        - src/motionhint/evaluation/odometry.py
        - src/motionhint/evaluation/depth.py
        - src/motionhint/evaluation/params.py
        - src/motionhint/evaluation/records.py
        - src/motionhint/evaluation/files.py
        - src/motionhint/seeds.py
        - src/motionhint/plots.py
        - src/motionhint/trajectory.py
        - src/motionhint/geometry.py
        - src/motionhint/kitti.py
        - src/motionhint/config.py
        - src/motionhint/fileio.py
        - models/finetune/${key}
        - ${dataset.root}
      params:
        - dataset.root
        - dataset.test_sequences
        - evaluate
        - ablations.${key}.system        # the MLflow tag
      metrics:
        - metrics/eval/${key}.json:
            cache: false
      plots:
        - plots/eval/${key}:
            cache: false

  # One stage per table. The v1..v9 slots list the rows' metrics files (the same rows as params report.tables;
  # tests/test_dag.py checks that both agree). A table with fewer rows repeats its last file.
  report:
    foreach:
      table1: {v1: monodepth2-baseline, v2: monodepth2-ground_truth, v3: monodepth2-paired, v4: monodepth2-unpaired,
               v5: monodepth2-unpaired, v6: monodepth2-unpaired, v7: monodepth2-unpaired, v8: monodepth2-unpaired,
               v9: monodepth2-unpaired}
      table2: {v1: scdepth-baseline, v2: scdepth-ground_truth, v3: scdepth-paired, v4: scdepth-unpaired,
               v5: scdepth-cv_hint, v6: scdepth-cv_hint, v7: scdepth-cv_hint, v8: scdepth-cv_hint, v9: scdepth-cv_hint}
      table3: {v1: monodepth2-baseline, v2: monodepth2-no_centralization, v3: monodepth2-no_scale_aug,
               v4: monodepth2-no_uncertainty, v5: monodepth2-no_threshold, v6: monodepth2-no_ppnet,
               v7: monodepth2-no_mlra, v8: monodepth2-unpaired, v9: monodepth2-cv_hint}
    do:
      cmd: python stages/report.py --table ${key}
      deps:
        - stages/report.py
        - src/motionhint/stage.py
        - src/motionhint/shared_params.py
        - src/motionhint/reporting/tables.py
        - src/motionhint/seeds.py
        - src/motionhint/reporting/verdict.py
        - src/motionhint/paper_numbers.yaml
        - src/motionhint/config.py
        - src/motionhint/fileio.py
        - metrics/eval/${item.v1}.json
        - metrics/eval/${item.v2}.json
        - metrics/eval/${item.v3}.json
        - metrics/eval/${item.v4}.json
        - metrics/eval/${item.v5}.json
        - metrics/eval/${item.v6}.json
        - metrics/eval/${item.v7}.json
        - metrics/eval/${item.v8}.json
        - metrics/eval/${item.v9}.json
        - metrics/finetune/${item.v1}.json
        - metrics/finetune/${item.v2}.json
        - metrics/finetune/${item.v3}.json
        - metrics/finetune/${item.v4}.json
        - metrics/finetune/${item.v5}.json
        - metrics/finetune/${item.v6}.json
        - metrics/finetune/${item.v7}.json
        - metrics/finetune/${item.v8}.json
        - metrics/finetune/${item.v9}.json
      params:
        - report
        - dataset.root                   # the tables' caption names the data, the sequences and the alignment
        - dataset.test_sequences
        - evaluate.align
      outs:
        - reports/${key}.md:
            cache: false
        - reports/${key}.tex:
            cache: false

  figures:
    cmd: python stages/figures.py
    deps:
      - stages/figures.py
      - src/motionhint/stage.py
      - src/motionhint/shared_params.py
      - src/motionhint/plots.py
      - src/motionhint/seeds.py
      - src/motionhint/reporting/tables.py
      - src/motionhint/reporting/figures.py
      - src/motionhint/reporting/verdict.py
      - src/motionhint/evaluation/odometry.py
      - src/motionhint/geometry.py
      - src/motionhint/kitti.py
      - src/motionhint/trajectory.py
      - src/motionhint/config.py
      - src/motionhint/fileio.py
      - src/motionhint/tracking/runs.py
      - models/finetune/monodepth2-baseline
      - models/finetune/monodepth2-unpaired
      - models/finetune/scdepth-baseline
      - models/finetune/scdepth-unpaired
      - ${dataset.root}
      # the verdict over seeds (reports/verdict.md, the forest plot, the gain scatter): every row of report.tables
      - metrics/eval/monodepth2-baseline.json
      - metrics/eval/monodepth2-ground_truth.json
      - metrics/eval/monodepth2-paired.json
      - metrics/eval/monodepth2-unpaired.json
      - metrics/eval/scdepth-baseline.json
      - metrics/eval/scdepth-ground_truth.json
      - metrics/eval/scdepth-paired.json
      - metrics/eval/scdepth-unpaired.json
      - metrics/eval/scdepth-cv_hint.json
      - metrics/eval/monodepth2-no_centralization.json
      - metrics/eval/monodepth2-no_scale_aug.json
      - metrics/eval/monodepth2-no_uncertainty.json
      - metrics/eval/monodepth2-no_threshold.json
      - metrics/eval/monodepth2-no_ppnet.json
      - metrics/eval/monodepth2-no_mlra.json
      - metrics/eval/monodepth2-cv_hint.json
      - metrics/finetune/monodepth2-baseline.json
      - metrics/finetune/monodepth2-ground_truth.json
      - metrics/finetune/monodepth2-paired.json
      - metrics/finetune/monodepth2-unpaired.json
      - metrics/finetune/scdepth-baseline.json
      - metrics/finetune/scdepth-ground_truth.json
      - metrics/finetune/scdepth-paired.json
      - metrics/finetune/scdepth-unpaired.json
      - metrics/finetune/scdepth-cv_hint.json
      - metrics/finetune/monodepth2-no_centralization.json
      - metrics/finetune/monodepth2-no_scale_aug.json
      - metrics/finetune/monodepth2-no_uncertainty.json
      - metrics/finetune/monodepth2-no_threshold.json
      - metrics/finetune/monodepth2-no_ppnet.json
      - metrics/finetune/monodepth2-no_mlra.json
      - metrics/finetune/monodepth2-cv_hint.json
    params:
      - report.out
      - report.tables
      - report.profile
      - report.metrics_dir
      - report.finetune_metrics_dir
      - dataset.root
      - dataset.test_sequences
      - evaluate.align
    outs:
      - reports/figures/fig1_trajectories.png:
          cache: false
      - reports/figures/training_curves.png:
          cache: false
      - reports/figures/forest_paired_changes.png:
          cache: false
      - reports/figures/gain_vs_labels.png:
          cache: false
      - reports/verdict.md:
          cache: false
      - reports/verdict.json:
          cache: false
      - reports/README.md:
          cache: false

# Plots of the evaluation stages (written by stages/evaluate.py under plots/eval/<name>/); one pair per
# evaluated model, the same names as the evaluate and evaluate_pretrain stages. `dvc plots diff` overlays
# revisions: aligned x-z trajectories of the test sequences, and the errors per segment length.
plots:
  - eval/pretrain-monodepth2/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: pretrain-monodepth2, aligned trajectories (x-z)
      x: {plots/eval/pretrain-monodepth2/trajectory_09.csv: x, plots/eval/pretrain-monodepth2/trajectory_10.csv: x}
      y: {plots/eval/pretrain-monodepth2/trajectory_09.csv: z, plots/eval/pretrain-monodepth2/trajectory_10.csv: z}
  - eval/pretrain-monodepth2/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: pretrain-monodepth2, errors per segment length
      x: length
      y: {plots/eval/pretrain-monodepth2/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/pretrain-scdepth/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: pretrain-scdepth, aligned trajectories (x-z)
      x: {plots/eval/pretrain-scdepth/trajectory_09.csv: x, plots/eval/pretrain-scdepth/trajectory_10.csv: x}
      y: {plots/eval/pretrain-scdepth/trajectory_09.csv: z, plots/eval/pretrain-scdepth/trajectory_10.csv: z}
  - eval/pretrain-scdepth/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: pretrain-scdepth, errors per segment length
      x: length
      y: {plots/eval/pretrain-scdepth/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-baseline/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-baseline, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-baseline/trajectory_09.csv: x, plots/eval/monodepth2-baseline/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-baseline/trajectory_09.csv: z, plots/eval/monodepth2-baseline/trajectory_10.csv: z}
  - eval/monodepth2-baseline/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-baseline, errors per segment length
      x: length
      y: {plots/eval/monodepth2-baseline/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-ground_truth/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-ground_truth, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-ground_truth/trajectory_09.csv: x, plots/eval/monodepth2-ground_truth/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-ground_truth/trajectory_09.csv: z, plots/eval/monodepth2-ground_truth/trajectory_10.csv: z}
  - eval/monodepth2-ground_truth/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-ground_truth, errors per segment length
      x: length
      y: {plots/eval/monodepth2-ground_truth/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-paired/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-paired, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-paired/trajectory_09.csv: x, plots/eval/monodepth2-paired/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-paired/trajectory_09.csv: z, plots/eval/monodepth2-paired/trajectory_10.csv: z}
  - eval/monodepth2-paired/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-paired, errors per segment length
      x: length
      y: {plots/eval/monodepth2-paired/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-unpaired/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-unpaired, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-unpaired/trajectory_09.csv: x, plots/eval/monodepth2-unpaired/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-unpaired/trajectory_09.csv: z, plots/eval/monodepth2-unpaired/trajectory_10.csv: z}
  - eval/monodepth2-unpaired/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-unpaired, errors per segment length
      x: length
      y: {plots/eval/monodepth2-unpaired/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-no_centralization/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-no_centralization, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-no_centralization/trajectory_09.csv: x, plots/eval/monodepth2-no_centralization/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-no_centralization/trajectory_09.csv: z, plots/eval/monodepth2-no_centralization/trajectory_10.csv: z}
  - eval/monodepth2-no_centralization/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-no_centralization, errors per segment length
      x: length
      y: {plots/eval/monodepth2-no_centralization/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-no_scale_aug/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-no_scale_aug, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-no_scale_aug/trajectory_09.csv: x, plots/eval/monodepth2-no_scale_aug/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-no_scale_aug/trajectory_09.csv: z, plots/eval/monodepth2-no_scale_aug/trajectory_10.csv: z}
  - eval/monodepth2-no_scale_aug/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-no_scale_aug, errors per segment length
      x: length
      y: {plots/eval/monodepth2-no_scale_aug/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-no_uncertainty/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-no_uncertainty, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-no_uncertainty/trajectory_09.csv: x, plots/eval/monodepth2-no_uncertainty/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-no_uncertainty/trajectory_09.csv: z, plots/eval/monodepth2-no_uncertainty/trajectory_10.csv: z}
  - eval/monodepth2-no_uncertainty/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-no_uncertainty, errors per segment length
      x: length
      y: {plots/eval/monodepth2-no_uncertainty/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-no_threshold/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-no_threshold, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-no_threshold/trajectory_09.csv: x, plots/eval/monodepth2-no_threshold/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-no_threshold/trajectory_09.csv: z, plots/eval/monodepth2-no_threshold/trajectory_10.csv: z}
  - eval/monodepth2-no_threshold/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-no_threshold, errors per segment length
      x: length
      y: {plots/eval/monodepth2-no_threshold/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-no_ppnet/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-no_ppnet, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-no_ppnet/trajectory_09.csv: x, plots/eval/monodepth2-no_ppnet/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-no_ppnet/trajectory_09.csv: z, plots/eval/monodepth2-no_ppnet/trajectory_10.csv: z}
  - eval/monodepth2-no_ppnet/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-no_ppnet, errors per segment length
      x: length
      y: {plots/eval/monodepth2-no_ppnet/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-no_mlra/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-no_mlra, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-no_mlra/trajectory_09.csv: x, plots/eval/monodepth2-no_mlra/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-no_mlra/trajectory_09.csv: z, plots/eval/monodepth2-no_mlra/trajectory_10.csv: z}
  - eval/monodepth2-no_mlra/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-no_mlra, errors per segment length
      x: length
      y: {plots/eval/monodepth2-no_mlra/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/scdepth-baseline/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: scdepth-baseline, aligned trajectories (x-z)
      x: {plots/eval/scdepth-baseline/trajectory_09.csv: x, plots/eval/scdepth-baseline/trajectory_10.csv: x}
      y: {plots/eval/scdepth-baseline/trajectory_09.csv: z, plots/eval/scdepth-baseline/trajectory_10.csv: z}
  - eval/scdepth-baseline/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: scdepth-baseline, errors per segment length
      x: length
      y: {plots/eval/scdepth-baseline/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/scdepth-ground_truth/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: scdepth-ground_truth, aligned trajectories (x-z)
      x: {plots/eval/scdepth-ground_truth/trajectory_09.csv: x, plots/eval/scdepth-ground_truth/trajectory_10.csv: x}
      y: {plots/eval/scdepth-ground_truth/trajectory_09.csv: z, plots/eval/scdepth-ground_truth/trajectory_10.csv: z}
  - eval/scdepth-ground_truth/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: scdepth-ground_truth, errors per segment length
      x: length
      y: {plots/eval/scdepth-ground_truth/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/scdepth-paired/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: scdepth-paired, aligned trajectories (x-z)
      x: {plots/eval/scdepth-paired/trajectory_09.csv: x, plots/eval/scdepth-paired/trajectory_10.csv: x}
      y: {plots/eval/scdepth-paired/trajectory_09.csv: z, plots/eval/scdepth-paired/trajectory_10.csv: z}
  - eval/scdepth-paired/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: scdepth-paired, errors per segment length
      x: length
      y: {plots/eval/scdepth-paired/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/scdepth-unpaired/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: scdepth-unpaired, aligned trajectories (x-z)
      x: {plots/eval/scdepth-unpaired/trajectory_09.csv: x, plots/eval/scdepth-unpaired/trajectory_10.csv: x}
      y: {plots/eval/scdepth-unpaired/trajectory_09.csv: z, plots/eval/scdepth-unpaired/trajectory_10.csv: z}
  - eval/scdepth-unpaired/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: scdepth-unpaired, errors per segment length
      x: length
      y: {plots/eval/scdepth-unpaired/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/monodepth2-cv_hint/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: monodepth2-cv_hint, aligned trajectories (x-z)
      x: {plots/eval/monodepth2-cv_hint/trajectory_09.csv: x, plots/eval/monodepth2-cv_hint/trajectory_10.csv: x}
      y: {plots/eval/monodepth2-cv_hint/trajectory_09.csv: z, plots/eval/monodepth2-cv_hint/trajectory_10.csv: z}
  - eval/monodepth2-cv_hint/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: monodepth2-cv_hint, errors per segment length
      x: length
      y: {plots/eval/monodepth2-cv_hint/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
  - eval/scdepth-cv_hint/trajectories:
      template: stages/plot_templates/trajectory_xz.json
      title: scdepth-cv_hint, aligned trajectories (x-z)
      x: {plots/eval/scdepth-cv_hint/trajectory_09.csv: x, plots/eval/scdepth-cv_hint/trajectory_10.csv: x}
      y: {plots/eval/scdepth-cv_hint/trajectory_09.csv: z, plots/eval/scdepth-cv_hint/trajectory_10.csv: z}
  - eval/scdepth-cv_hint/segment_errors:
      template: stages/plot_templates/segment_errors.json
      title: scdepth-cv_hint, errors per segment length
      x: length
      y: {plots/eval/scdepth-cv_hint/segment_errors.csv: [t_err_pct, r_err_deg_per_100m]}
