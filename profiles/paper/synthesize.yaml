# Paper profile: MonoDepth2's 640x192 and KITTI's sequence lengths (about 43,500 frames in all; every
# sequence is longer than the default's minimum lengths, which are switched off).
synthesize:
  height: 192
  width: 640
  frame_scale: 1.0
  min_frames: 200
  max_frames: 5000
  min_length_m: {"09": 0.0, "10": 0.0}
