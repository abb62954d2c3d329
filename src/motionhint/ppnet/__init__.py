"""PPnet: the motion model of MotionHint (phase 2).

PPnet predicts the next camera pose, and how uncertain that prediction is, from the 20 poses before it.

Modules (one concept each, so that a DVC stage depends on what it uses; the fine-tunes import only ``model``,
``labels`` and ``checkpoints``, the Pose Manager's fill none of them):

* :mod:`~motionhint.ppnet.params`: the ``ppnet`` section of params.yaml (strict dataclasses).
* :mod:`~motionhint.ppnet.model`: the network :class:`~motionhint.ppnet.model.PPNet`, its recipe switches,
  its state-dict layout and the loss (paper eq. 2).
* :mod:`~motionhint.ppnet.labels`: phase-3 geometry: centralization modes, window inputs from relative motions,
  pseudo labels, uncertainty and confidence.
* :mod:`~motionhint.ppnet.windows`: training and test windows, their scaling and validation split.
* :mod:`~motionhint.ppnet.data`: reading the training poses (ground truth, imported trajectories).
* :mod:`~motionhint.ppnet.scales`: scale-augmentation ranges and the evaluation's reference scale.
* :mod:`~motionhint.ppnet.train`: training.
* :mod:`~motionhint.ppnet.evaluate`: next-pose evaluation against constant velocity.
* :mod:`~motionhint.ppnet.checkpoints`: ``ppnet.pth`` / ``ppnet.json`` writing and loading (the authors'
  released weights included).
* :mod:`~motionhint.ppnet.variant`: a whole variant (what the ppnet stage runs).

The prediction figure (like the paper's Fig. 4) is :func:`motionhint.plots.prediction_figure`.

Numerics are pure functions; file reading (``data``, :func:`~motionhint.ppnet.scales.read_pretrain_metrics`),
checkpoints and the figure are at the edges.
"""
