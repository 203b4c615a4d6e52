# Issue 28's deciding experiment for the Transformer defaults (docs/results.md, "Why the
# multi-task Transformers ignored their cost target"): multi-task CDT on the four Car datasets,
# the two candidate changes in a 2 x 2 design (state statistics per task or pooled over the tasks;
# PyTorch's or OSRL's initialisation), no data-side practice in any arm, 5 paired seeds, at the
# same scale and evaluation as car-decisive.yaml and car-defaults.yaml. Every setting is given
# explicitly, so the file means the same whatever the defaults are.
#   GEODT_DATA=/path/to/data geodt study run studies/car-defaults-arms.yaml --jobs 2
version: 1
name: car-defaults-arms
description: pooled state statistics and OSRL's initialisation, each on and off, for multi-task CDT on the Car family, 5 seeds.

datasets:
  car:
    manifest: manifests/collected.yaml
    ids: [car-run, car-circle, car-reach, car-gather]

defaults:
  - model.embed_dim=64
  - model.n_layers=2
  - model.context=10
  - prompt.length=10
  - data.episode_weighting=uniform
  - data.augment=0
scale:
  - train.steps=3000
  - train.batch_size=64
  - train.learning_rate=0.0005
  - train.warmup_steps=500
  - train.log_every=100
  - train.checkpoint_every=500
  - train.eval_every=3000

methods:
  neither: {model: cdt, overrides: [data.state_norm=task, model.init=pytorch]}
  pooled: {model: cdt, overrides: [data.state_norm=pooled, model.init=pytorch]}
  init-osrl: {model: cdt, overrides: [data.state_norm=task, model.init=osrl]}
  both: {model: cdt, overrides: [data.state_norm=pooled, model.init=osrl]}
seeds: [0, 1, 2, 3, 4]

evaluation:
  episodes: 5
  seeds: [0, 1, 2]
  envs: 15
  checkpoint: last
  target_costs: [0, 40]

report:
  format: markdown
