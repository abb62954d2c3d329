"""The embedded synthetic benchmark: KITTI-format sequences rendered from a procedural world.

- :mod:`~motionhint.synthetic.roads`       road cross-section styles and centrelines (lines and arcs)
- :mod:`~motionhint.synthetic.layout`      the road network and the planned route of a sequence
- :mod:`~motionhint.synthetic.ground`      the ground field the renderer samples (offsets, distances, road index)
- :mod:`~motionhint.synthetic.scene`       the solids placed along the roads, the ``synthesize.world`` params
- :mod:`~motionhint.synthetic.motion`      speed profile, kinematic bicycle model, driver, suspension, road surface,
                                           camera poses
- :mod:`~motionhint.synthetic.motion_stats` motion statistics of pose sequences (how KITTI-like a drive is)
- :mod:`~motionhint.synthetic.render`      per-pixel analytic ray casting (candidate selection, intersections)
- :mod:`~motionhint.synthetic.shading`     the colour of what a ray hits (sun, haze, road zones, markings, windows)
- :mod:`~motionhint.synthetic.textures`    the filtered procedural textures and box-filtered patterns
- :mod:`~motionhint.synthetic.raster`      ``remap_flat``: cv2.remap at flat coordinate arrays
- :mod:`~motionhint.synthetic.orbslam_sim` simulated monocular ORB-SLAM2 keyframe trajectories (error model)
- :mod:`~motionhint.synthetic.benchmark`   writes the dataset (KITTI layout) and the preview figure
- :mod:`~motionhint.synthetic.params`      the ``synthesize:`` params section
- ``motionhint synthesize``: :mod:`motionhint.cli.synthesize`
"""
