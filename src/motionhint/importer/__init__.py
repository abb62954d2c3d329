"""The import_trajectories stage family: SLAM trajectories -> per-frame, segmented, quality-gated trajectories.

Modules (import them directly; importing this package loads nothing):

``params``    the ``trajectories:`` section (sources, runs, import and quality settings)
``segments``  association, segmentation, interpolation: the import of one trajectory (pure)
``quality``   a sequence's metrics from its segments and the quality gate (pure)
``files``     the file edges: keyframe files, running a SLAM, a whole source, the reports
"""
