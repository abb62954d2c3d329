"""The evaluate stage family: the metrics of a model's predictions against the ground truth.

Modules (import them directly; importing this package loads nothing):

``odometry``  KITTI odometry metrics with kitti-odom-eval semantics (segment errors, ATE, RPE): pure numerics
``depth``     Eigen / MonoDepth2 depth metrics: pure numerics
``params``    the ``evaluate`` params section
``records``   what the stage records of one model (metrics JSON, the plots' CSV text, the printed lines): pure
``files``     a model folder's predictions in, the plots folder out (the I/O edge)
"""
