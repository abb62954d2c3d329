# Study profile: the default profile with every row fine-tuned (and evaluated) with three seeds, so that the
# tables show mean +- std and mark the changes larger than the seed-to-seed spread.
# Measured (docs/performance.md, "The seed study"): 120.8 min for the 50 stages on the 2-core machine while it
# was shared with other jobs (load 3-16; the fine-tunes 2.5-4 min a row for the three seeds); on an idle machine
# it was estimated at ~58 min (not measured). Result: no row's change exceeds the seed-to-seed spread.
finetune:
  seeds: [0, 1, 2]
