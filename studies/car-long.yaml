# The decisive comparison of GeoDT and CDT (issue 28): the four Car datasets, 5 paired training
# seeds, 24,000 steps (8x the Car study), everything else at the Car study's scale. Each run
# keeps a snapshot every 3000 steps (train.snapshot_every) and is evaluated at 3k, 6k and 12k
# steps and at its end (24k), so the learning curves come from one run per seed; the budget
# sweep is at the end. The report's "Learning curves" section holds the criterion's numbers
# (docs/results.md states the criterion): GeoDT minus CDT, seed-paired, at 24k steps and over the
# curve's area, with percentile-bootstrap 95% intervals over the 5 seeds.
#   GEODT_DATA=/path/to/data geodt study run studies/car-long.yaml --jobs 2
# About 6 h of 2 CPU cores; resumable (a training run continues from its last checkpoint).
version: 1
name: car-long
description: GeoDT against CDT on the Car family, 5 seeds, 24k steps, evaluated along training.

datasets:
  car:
    manifest: manifests/collected.yaml
    ids: [car-run, car-circle, car-reach, car-gather]

defaults:
  - model.embed_dim=64
  - model.n_layers=2
  - model.context=10
  - prompt.length=10
scale:
  - train.steps=24000
  - train.batch_size=64
  - train.learning_rate=0.0005
  - train.log_every=500
  - train.checkpoint_every=500
  - train.snapshot_every=3000
  - train.eval_every=24000

methods:
  geodt: {model: geodt}
  cdt: {model: cdt}
seeds: [0, 1, 2, 3, 4]

evaluation:
  episodes: 5
  seeds: [0, 1, 2]
  envs: 15
  checkpoint: last
  checkpoints: [step-3000, step-6000, step-12000]
  sweep:
    costs: "0:40:5"
    episodes: 4
    seeds: [0]
    envs: 20

report:
  format: both
