# Study profile: the default profile with every row fine-tuned (and evaluated) with three seeds, so that the
# tables show mean +- std and mark the changes larger than the seed-to-seed spread.
# Measured (docs/performance.md, "The seed study"): 51.9 min for the 50 stages from scratch on an idle 2-core
# machine (`bench/pipeline_profile.py --profile study --jobs 2`; the 16 fine-tunes 3.2-4.6 min each for the three
# seeds). Result: MonoDepth2's setups lower the mean ATE, inside the seed-to-seed spread; SC-Depth's raise it.
finetune:
  seeds: [0, 1, 2]
