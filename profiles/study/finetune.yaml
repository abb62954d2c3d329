# Study profile: the default profile with every row fine-tuned (and evaluated) with three seeds, so that the
# tables show mean +- std and mark the changes larger than the seed-to-seed spread.
# Estimated from docs/performance.md (2 cores, idle; the default profile's 14 rows): synthesize + import +
# pretrain + ppnet 22 min once; fine-tunes 9.5 min for 14 rows -> ~10.9 min for the 16 rows per seed, of which
# ~1.3 min is process start-up paid once (the seeds loop inside each stage), and the Pose Manager fill is
# repeated per seed (+~45 s per seed); evaluations ~2.6 min + ~2.7 min for the two further seeds; reports
# 0.5 min. About 22 + 10.9 + 2 x 9.6 + 2.6 + 2.7 + 0.5 = ~58 min, not measured (a longer benchmark grows the
# fine-tune and evaluation parts: with the default profile at 60 min the study stays under ~90 min).
finetune:
  seeds: [0, 1, 2]
