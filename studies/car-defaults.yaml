# Issue 28's check of the chosen Transformer defaults together (docs/results.md, "Why the
# multi-task Transformers ignored their cost target"): car-decisive.yaml changed one setting at a
# time; here CDT and GeoDT train with all of them at once (states scaled with statistics pooled
# over the tasks, OSRL's initialisation, no data-side practices), at the same scale, seeds and
# evaluation as car-decisive.yaml, so its rows compare with that study's.
#   GEODT_DATA=/path/to/data geodt study run studies/car-defaults.yaml --jobs 2
version: 1
name: car-defaults
description: multi-task CDT and GeoDT with pooled state statistics, OSRL's initialisation and no data-side practices, on the Car family.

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
  - train.steps=3000
  - train.batch_size=64
  - train.learning_rate=0.0005
  - train.log_every=100
  - train.checkpoint_every=500
  - train.eval_every=3000

methods:
  cdt-chosen: {model: cdt, overrides: [data.state_norm=pooled, model.init=osrl, data.episode_weighting=uniform, data.augment=0]}
  geodt-chosen: {model: geodt, overrides: [data.state_norm=pooled, model.init=osrl, data.episode_weighting=uniform, data.augment=0]}
seeds: [0, 1, 2]

evaluation:
  episodes: 5
  seeds: [0, 1, 2]
  envs: 15
  checkpoint: last
  target_costs: [0, 40]

report:
  format: markdown
