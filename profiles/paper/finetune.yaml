# Paper profile (the authors' fine-tuning script): Adam at lr 1e-7 on the published model, batch 12, 20 epochs
# with x0.1 from the 15th epoch, MLRA every 1250 labelled samples as the authors' scripts run it (--update_once
# left commented out: equalise first, then the clipped lambda rule with lambda = max(1 - epoch, -2), weights not
# renormalised), the Pose Manager filled by a full forward pass of the pre-trained model (each entry with its
# photometric loss), and samples without a confident label skipped altogether ("If not, we skip this training
# sample"; a batch without any takes no optimizer step). docs/paper-profile.md cites every number.
finetune:
  train:
    epochs: 20
    max_steps_per_epoch: null
    batch_size: 12
    lr: 1.0e-7
    lr_milestones: [14]         # StepLR(15) stepped at the start of every epoch: x0.1 from the 15th epoch on
    lr_gamma: 0.1
    num_workers: 4
    log_every: 10
    checkpoint_every: 1000
  baseline_train:               # the paper's baseline: the published model trained on for ~80 epochs
    epochs: 80
    lr_milestones: [14, 29, 44, 59, 74]
  cache: true
  fill: forward
  unlabelled: skip
  motion_convention: authors    # the pair t -> t+1 compared as the pose network's matrices (get_weak_supervision)
  predict_batch: 16
  depth_stride: 1
  mlra_samples: 1250
  mlra_mode: periodic
  mlra_lambda: 1.0
  mlra_lambda_slope: -1.0
  mlra_lambda_end: -2.0
  mlra_normalise: false
