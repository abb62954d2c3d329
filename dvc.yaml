# The MotionHint DAG. Stage commands are thin scripts over the library (src/motionhint).
# Every stage reads params.yaml; `dvc exp run -S key=value` changes one value for one experiment.
stages:
  synthesize:
    cmd: python stages/synthesize.py
    deps:
      - stages/synthesize.py
      - src/motionhint/synthetic
    params:
      - seed
      - synthesize
    outs:
      - data/synthetic
      - reports/figures/synthetic_preview.png:
          cache: false

  import_trajectories:
    foreach: ${trajectories.sources}
    do:
      cmd: python stages/import_trajectories.py --source ${key}
      deps:
        - stages/import_trajectories.py
        - src/motionhint/importer.py
        - src/motionhint/trajectory.py
        - ${item.path}
        - ${item.dataset}
      params:
        - trajectories.out
        - trajectories.sources.${key}
        - trajectories.import
        - trajectories.quality
      outs:
        - data/trajectories/${key}

  pretrain:
    foreach: [monodepth2, scdepth]
    do:
      cmd: python stages/pretrain.py --system ${item}
      deps:
        - stages/pretrain.py
        - src/motionhint/ssmvo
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

  ppnet:
    foreach: ${ppnet.variants}
    do:
      cmd: python stages/ppnet.py --variant ${key}
      deps:
        - stages/ppnet.py
        - src/motionhint/ppnet.py
        - data/trajectories/orbslam2_paired
        - data/trajectories/orbslam2_unpaired
        - ${dataset.root}
        - metrics/pretrain/monodepth2.json
        - metrics/pretrain/scdepth.json
      params:
        - seed
        - dataset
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

  finetune:
    foreach: ${ablations}
    do:
      cmd: python stages/finetune.py --ablation ${key}
      deps:
        - stages/finetune.py
        - src/motionhint/finetune.py
        - src/motionhint/ssmvo
        - models/pretrain/${item.system}
        - models/ppnet/${item.ppnet}
        - ${dataset.root}
      params:
        - seed
        - device
        - num_threads
        - dataset
        - pretrain.common
        - pretrain.${item.system}
        - finetune
        - ablations.${key}
      outs:
        - models/finetune/${key}

  evaluate_pretrain:
    foreach: [monodepth2, scdepth]
    do:
      cmd: python stages/evaluate.py --model-dir models/pretrain/${item} --name pretrain-${item}
      deps:
        - stages/evaluate.py
        - src/motionhint/evaluation.py
        - models/pretrain/${item}
        - ${dataset.root}
      params:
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
        - src/motionhint/evaluation.py
        - models/finetune/${key}
        - ${dataset.root}
      params:
        - dataset.test_sequences
        - evaluate
      metrics:
        - metrics/eval/${key}.json:
            cache: false
      plots:
        - plots/eval/${key}:
            cache: false

  # One stage per table. The v1..v8 slots list the rows' metrics files (the same rows as params report.tables;
  # tests/test_dag.py checks that both agree). A table with fewer rows repeats its last file.
  report:
    foreach:
      table1: {v1: monodepth2-baseline, v2: monodepth2-ground_truth, v3: monodepth2-paired, v4: monodepth2-unpaired,
               v5: monodepth2-unpaired, v6: monodepth2-unpaired, v7: monodepth2-unpaired, v8: monodepth2-unpaired}
      table2: {v1: scdepth-baseline, v2: scdepth-ground_truth, v3: scdepth-paired, v4: scdepth-unpaired,
               v5: scdepth-unpaired, v6: scdepth-unpaired, v7: scdepth-unpaired, v8: scdepth-unpaired}
      table3: {v1: monodepth2-baseline, v2: monodepth2-no_centralization, v3: monodepth2-no_scale_aug,
               v4: monodepth2-no_uncertainty, v5: monodepth2-no_threshold, v6: monodepth2-no_ppnet,
               v7: monodepth2-no_mlra, v8: monodepth2-unpaired}
    do:
      cmd: python stages/report.py --table ${key}
      deps:
        - stages/report.py
        - src/motionhint/reporting.py
        - src/motionhint/paper_numbers.yaml
        - metrics/eval/${item.v1}.json
        - metrics/eval/${item.v2}.json
        - metrics/eval/${item.v3}.json
        - metrics/eval/${item.v4}.json
        - metrics/eval/${item.v5}.json
        - metrics/eval/${item.v6}.json
        - metrics/eval/${item.v7}.json
        - metrics/eval/${item.v8}.json
      params:
        - report
      outs:
        - reports/${key}.md:
            cache: false
        - reports/${key}.tex:
            cache: false

  figures:
    cmd: python stages/figures.py
    deps:
      - stages/figures.py
      - src/motionhint/plots.py
      - models/finetune/monodepth2-baseline
      - models/finetune/monodepth2-unpaired
      - models/finetune/scdepth-baseline
      - models/finetune/scdepth-unpaired
      - ${dataset.root}
    params:
      - report
    outs:
      - reports/figures/fig1_trajectories.png:
          cache: false
      - reports/figures/training_curves.png:
          cache: false
      - reports/README.md:
          cache: false
