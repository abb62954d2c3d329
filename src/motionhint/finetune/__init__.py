"""MotionHint phase 3: the Pose Manager, pseudo labels, the motion loss and MLRA.

The fine-tuning loss is ``L = w1 * L_origin + w2 * L_motion`` (paper, "Combining Losses"). Modules (one concept
each, so that a DVC stage depends on what it uses: ``fill@<system>`` imports ``fill``, ``pose_manager`` and
``vectors`` only, none of the motion loss or MLRA):

* :mod:`~motionhint.finetune.options`: the ``finetune`` section and an ``ablations`` row (strict dataclasses).
* :mod:`~motionhint.finetune.vectors`: the PPnet window's length and centre, mirroring of 6-vectors.
* :mod:`~motionhint.finetune.pose_manager`: :class:`~motionhint.finetune.pose_manager.PoseManager`.
* :mod:`~motionhint.finetune.pseudo_labels`: the ground-truth and constant-velocity labels, the confidence, the
  gate and the per-pair motion errors (PPnet's own labels are :mod:`motionhint.ppnet.labels`).
* :mod:`~motionhint.finetune.mlra`: multi-loss rebalancing.
* :mod:`~motionhint.finetune.diagnostics`: the labels' and the predictions' errors against the ground truth.
* :mod:`~motionhint.finetune.objective`: :class:`~motionhint.finetune.objective.MotionHint`, the loss hook.
* :mod:`~motionhint.finetune.fill`: the Pose Manager fill (stage ``fill@<system>``) and its files.
* :mod:`~motionhint.finetune.run`: :func:`~motionhint.finetune.run.run_finetune`, one fine-tune on loaded objects.
* :mod:`~motionhint.finetune.records`: what a fine-tune row records (its metrics, over seeds), its resume key.
* :mod:`~motionhint.finetune.files`: the file edges of ``stages/finetune.py`` (ground truth in, predictions out).

The Pose Manager, the labels, the motion loss and MLRA are numerics without file I/O. Seed folders of a
multi-seed fine-tune are :mod:`motionhint.seeds`.

Conventions
-----------
* **Motions are compared in the project convention.** The Pose Manager stores ``rel_k = inv(G_{k-1}) @ G_k``
  as ``[t, axis-angle]`` 6-vectors (docs/architecture.md), PPnet consumes and produces that convention, and the
  systems report their predictions ``rel_prev`` (t-1 -> t) and ``rel_next`` (t -> t+1) in it, so the label and
  the prediction are compared without any conversion. The authors' MonoDepth2 code compares the pose network's
  own matrices ``M`` (``cam_T_cam``), i.e. ``inv(rel)`` for the +1 source and ``rel`` for the -1 source. The
  rotation part of the error is the same in both conventions (the axis-angle of an inverse is the negated
  vector); the translation parts differ only by the rotation of the translation (``-R^T t``), a second-order
  difference for the few-degree rotations between consecutive frames. One convention for both sources keeps
  the two errors comparable and the code free of per-system special cases. ``finetune.motion_convention:
  authors`` (the paper profile) compares the +1 pair as the authors do, ``|| se(L^-1) - se(P^-1) ||``
  (:func:`~motionhint.finetune.pseudo_labels.pair_errors_authors`); ``bench/motion_convention.py`` measures the
  gap (docs/paper-profile.md).
* **Flipped samples** (``batch["flip"]``): a horizontally mirrored image pair sees the mirrored motion
  ``S rel S`` with ``S = diag(-1, 1, 1)``, whose 6-vector is ``[-tx, ty, tz, rx, -ry, -rz]``
  (:func:`~motionhint.finetune.vectors.mirror`). There is one store per (sequence, camera side); a flipped sample's
  predictions are mirrored back before they are stored, and its pseudo labels (computed from the unflipped store)
  are mirrored into the flipped frame before they are compared with its predictions. Mirroring is an isometry of
  the 6-vectors, so the error is the same as comparing in the unflipped frame. (The authors' code stores flipped
  predictions unmirrored.)
* **Per-pixel combination.** In MonoDepth2 every pixel takes the motion error of the source frame that its
  minimum reprojection chose (identity-reprojection winners included: they too belong to one source), and the
  result is averaged over pixels and scales like the photometric loss. The motion error of a source is one
  number per sample, so that pixel average equals exactly ``sum_s share_s * err_s`` with ``share_s`` the
  fraction of pixels that chose source ``s`` -- the systems' ``source_weights``. SC-Depth has no per-pixel
  minimum: the photometric losses of both pairs (each warped both ways) are averaged over their valid pixels,
  so every valid pixel of a pair carries that pair's motion; the natural equivalent is to weight each pair's
  motion error by its share of the valid pixels, which is what SC-Depth's ``source_weights`` report.
* **Samples without a label** (no valid 20-frame window, or a confidence at or below the threshold) get no
  motion loss. ``finetune.unlabelled: keep`` keeps their original loss: ``L_origin`` is the system's batch loss
  and ``L_motion`` the batch mean of the per-sample motion losses (0 for the unlabelled ones), so every row
  differs from the baseline only by the motion term. ``skip`` follows the paper ("we skip this training
  sample") and the authors' script: both terms are means over the labelled samples only, and a batch without
  any labelled sample takes no optimizer step at all (counted as a skipped batch).
* **Window validity.** The label for target ``T`` needs the 19 motions of frames ``T-20 .. T-1`` (entries
  ``T-19 .. T-1``), all filled; entry 0 never exists (no motion into frame 0), so ``T >= 20``. The two pairs of
  a sample at frame ``f`` (targets ``f`` and ``f + 1``) are gated separately.
* **MLRA normalisation.** With ``mlra_normalise`` (the default profile) the weights are rescaled to sum to 1
  after each re-balancing (they start at ``(0.5, 0.5)``, so they stay a convex combination); the authors' code
  (the paper profile) leaves them as the rules give them. Only the ratio ``w2 / w1`` shapes an Adam update (Adam
  is invariant to a common scale of the loss, up to its epsilon), so the normalisation mainly fixes the scale in
  which the losses are logged. MLRA's period (``once``: one equalising update; ``periodic``: the authors'
  clipped lambda rule after it, lambda per epoch) counts the samples that have a motion loss with ``skip``
  (the authors' counter), every sample with ``keep``. MLRA's statistics are the mean losses over the last
  ``mlra_samples`` training samples, each loss averaged over the samples it exists for: with ``unlabelled: keep``
  the motion loss over the labelled samples only (what the authors' ``skip`` training sees), so that rare labels do
  not get a weight inflated by the unlabelled samples' zeros (measured: 2.5 % labelled samples left the photometric
  loss a weight of 0.01).
* **Pose Manager fill.** ``forward`` (the authors'): a full forward pass of the pre-trained system over the
  un-augmented training set in eval mode, written with the same lower-loss rule as training. ``pose``: the
  pose network over every consecutive pair, stored with loss +inf (any training sample then replaces it).
* **PPnet runs on the CPU** whatever the training device: it is tiny, and the window chaining and LSTM would
  cost more in kernel launches on a GPU than in arithmetic on the CPU.
* **Multi-process training** (``torchrun``): every rank fills its own Pose Manager from the same pre-trained
  model, and after every step each rank applies every rank's predictions in rank order (one ``all_gather``),
  which is the order of the global batch, so the copies stay identical and equal to a single process's over
  the same global batches. One ``all_reduce`` per step gives every rank's MLRA the global batch's loss sums
  and counts; with ``skip`` the slices' terms are scaled so that DDP's gradient average is that of the global
  batch's labelled samples, and a global batch without any label is skipped everywhere. Batch-norm statistics
  are per rank (as in any DDP run without synchronised batch norm).
* **Label diagnostics** (:class:`~motionhint.finetune.diagnostics.LabelDiagnostics`): every step's labelled (and
  full-window) pairs are compared, label and prediction alike, with the true motion after a per-sequence
  least-squares scale fitted on the predictions; the sums stream over the whole fine-tune and land in the summary
  (``label_diagnostics``). Under ``torchrun`` each rank's diagnostics cover its own slice of the batches.
"""
