# The paper's own numbers, carried into the project as data.
# Source: Wang, Wang, Manocha, "MotionHint: Self-Supervised Monocular Visual Odometry with Motion Constraints",
# ICRA 2022, Tables I-III (KITTI odometry, sequences 09 and 10; t_err in %, r_err in deg/100 m, ATE in m).
# null = the paper reports that the network could not converge ("x").
source: "MotionHint (ICRA 2022), Tables I-III"
metrics: [t_err_pct, r_err_deg_per_100m, ate_m]
tables:
  table1:
    title: "Table I: MonoDepth2 and MotionHint"
    rows:
      monodepth2-baseline: {label: "MonoDepth2 (Baseline)", mh: false,
                            "09": [14.837, 3.299, 68.180], "10": [12.097, 4.949, 19.408]}
      monodepth2-ground_truth: {label: "MonoDepth2 + PPnet (Ground Truth)", mh: true,
                                "09": [13.502, 2.998, 62.337], "10": [10.377, 4.453, 17.541]}
      monodepth2-paired: {label: "MonoDepth2 + PPnet (Paired Pose)", mh: true,
                          "09": [14.071, 3.099, 64.704], "10": [10.976, 4.495, 17.752]}
      monodepth2-unpaired: {label: "MonoDepth2 + PPnet (Unpaired Pose)", mh: true,
                            "09": [11.562, 2.601, 54.456], "10": [10.088, 3.949, 15.517]}
  table2:
    title: "Table II: SC-Depth and MotionHint"
    rows:
      scdepth-baseline: {label: "SC-Depth (Baseline)", mh: false,
                         "09": [8.035, 1.936, 23.777], "10": [7.949, 3.752, 12.421]}
      scdepth-ground_truth: {label: "SC-Depth + PPnet (Ground Truth)", mh: true,
                             "09": [7.802, 1.459, 14.986], "10": [8.270, 2.969, 11.870]}
      scdepth-paired: {label: "SC-Depth + PPnet (Paired Pose)", mh: true,
                       "09": [8.171, 1.628, 23.773], "10": [7.562, 3.170, 12.055]}
      scdepth-unpaired: {label: "SC-Depth + PPnet (Unpaired Pose)", mh: true,
                         "09": [8.178, 1.504, 17.823], "10": [8.096, 2.736, 11.625]}
  table3:
    title: "Table III: ablation study on MonoDepth2 (PPnet trained on unpaired poses)"
    rows:
      monodepth2-baseline: {label: "MonoDepth2 (Baseline)", mh: false,
                            "09": [14.837, 3.299, 68.180], "10": [12.097, 4.949, 19.408]}
      monodepth2-no_centralization: {label: "PPnet w/o pose centralization", mh: true, "09": null, "10": null}
      monodepth2-no_scale_aug: {label: "PPnet w/o scale augmentation", mh: true, "09": null, "10": null}
      monodepth2-no_uncertainty: {label: "PPnet not using uncertainty", mh: true,
                                  "09": [15.442, 3.388, 70.629], "10": [12.015, 4.963, 19.624]}
      monodepth2-no_threshold: {label: "PPnet using uncertainty w/o threshold", mh: true,
                                "09": [15.302, 3.345, 69.762], "10": [11.736, 4.930, 19.549]}
      monodepth2-no_ppnet: {label: "w/o PPnet (pseudo labels from ground truth)", mh: true,
                            "09": [15.446, 3.393, 70.480], "10": [12.108, 4.901, 19.199]}
      monodepth2-no_mlra: {label: "w/o MLRA (sum the two losses)", mh: true,
                           "09": [12.966, 2.882, 60.490], "10": [10.890, 4.365, 17.104]}
      monodepth2-unpaired: {label: "MonoDepth2 + PPnet + MLRA", mh: true,
                            "09": [11.562, 2.601, 54.456], "10": [10.088, 3.949, 15.517]}
# The authors' README later reports for MonoDepth2 + PPnet (Unpaired Pose):
# 09: 9.761 / 2.226 / 46.036, 10: 8.679 / 3.334 / 13.282.
