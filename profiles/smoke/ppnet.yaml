# Smoke profile: a couple of epochs on the short synthetic sequences (60-140 frames), so that every ppnet@<variant>
# stage takes seconds; the validation blocks are small enough to leave training windows between them.
ppnet:
  train:
    epochs: 2
    batch_size: 64
    val_block: 20
    progress: false
