"""The embedded synthetic benchmark: KITTI-format sequences rendered from a procedural world.

- :mod:`~motionhint.synthetic.world`       road network, planned route, ground field, objects
- :mod:`~motionhint.synthetic.motion`      speed profile, kinematic bicycle model, driver, suspension, road surface,
                                           camera poses
- :mod:`~motionhint.synthetic.motion_stats` motion statistics of pose sequences (how KITTI-like a drive is)
- :mod:`~motionhint.synthetic.render`      per-pixel analytic ray casting with filtered procedural textures
- :mod:`~motionhint.synthetic.raster`      ``remap_flat``: cv2.remap at flat coordinate arrays
- :mod:`~motionhint.synthetic.orbslam_sim` simulated monocular ORB-SLAM2 keyframe trajectories (error model)
- :mod:`~motionhint.synthetic.benchmark`   writes the dataset (KITTI layout) and the preview figure
- :mod:`~motionhint.synthetic.params`      the ``synthesize:`` params section
- ``motionhint synthesize``: :mod:`motionhint.cli.synthesize`
"""
