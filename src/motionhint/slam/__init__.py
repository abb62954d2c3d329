"""Running a SLAM system over a dataset's frames (ORB-SLAM3 through the ``pyorbslam3`` bindings).

* :mod:`motionhint.slam.vocabulary`: DBoW2 vocabularies of ORB descriptors (pure numerics and the text format);
* :mod:`motionhint.slam.orbslam3`: the engine (settings from the dataset's calibration, one run per sequence,
  the files ORB-SLAM users know).

Running a SLAM is not importing one: :mod:`motionhint.importer_io` reads what the engine wrote exactly as it
reads a user's files.
"""
