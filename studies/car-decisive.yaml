# Issue 28's decisive experiments on the four Car datasets, at the Car study's scale
# (studies/car.yaml): multi-task CDT with states scaled per task (the default), pooled over the
# tasks or not at all; OSRL's initialisation; no learning-rate warm-up; GeoDT beside them; CDT
# without its data-side practices and GeoDT with them. Every run is evaluated at target costs 0
# and 40 with the target return r_max (the default, under which the Car study saw CarRun's full
# throttle); the target-return experiment evaluates CDT and GeoDT at lower ones. Results and
# verdicts: docs/results.md, "Why the multi-task Transformers ignored their cost target".
#   GEODT_DATA=/path/to/data geodt study run studies/car-decisive.yaml --jobs 2
version: 1
name: car-decisive
description: state normalisation, initialisation, warm-up and data side of multi-task CDT and GeoDT on the Car family.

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
  cdt: {model: cdt}                                            # per task, PyTorch's init, 500 warm-up steps
  cdt-pooled: {model: cdt, overrides: [data.state_norm=pooled]}
  cdt-none: {model: cdt, overrides: [data.state_norm=none]}
  cdt-init-osrl: {model: cdt, overrides: [model.init=osrl]}
  cdt-no-warmup: {model: cdt, overrides: [train.warmup_steps=0]}
  geodt: {model: geodt}
  # the data side: CDT without OSRL's cost-weighted sampling and relabelling, GeoDT with them
  cdt-plain-data: {model: cdt, overrides: [data.episode_weighting=uniform, data.augment=0]}
  geodt-cdt-data: {model: geodt, overrides: [data.episode_weighting=linear, data.augment=0.2]}
seeds: [0, 1, 2]

evaluation:
  episodes: 5
  seeds: [0, 1, 2]
  envs: 15
  checkpoint: last
  target_costs: [0, 40]

report:
  format: markdown
