# Paper profile: the sequences the paper leaves out of the PPnet training sets "because of their visually
# inaccurate results" (of ORB-SLAM2: 01 and 08 of the paired set, 14 and 21 of the unpaired one). With another SLAM
# on KITTI, set trajectories.quality.exclude to [] and let the quality gate decide.
trajectories:
  quality:
    exclude: ["01", "08", "14", "21"]
