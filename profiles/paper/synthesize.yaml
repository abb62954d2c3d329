# Paper profile: MonoDepth2's 640x192 and KITTI's sequence lengths (about 43,500 frames in all).
synthesize:
  height: 192
  width: 640
  frame_scale: 1.0
  min_frames: 200
  max_frames: 5000
  min_length_m: {}
