# Smoke profile: tiny images and short sequences so that the whole benchmark renders in seconds; the test
# sequences 09 and 10 are still driven until they are >= 120 m long (segment metrics at short lengths exist).
synthesize:
  height: 32
  width: 96
  frame_scale: 0.03
  min_frames: 60
  max_frames: 140
  min_length_m: {"09": 120.0, "10": 120.0}
  extend_factor: 3.0
  world: {view_distance: 120.0}
