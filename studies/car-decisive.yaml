# Issue 28's decisive experiments on the four Car datasets, at the Car study's scale
# (studies/car.yaml): multi-task CDT with states scaled per task (the default), pooled over the
# tasks or not at all; OSRL's initialisation; no learning-rate warm-up; GeoDT beside them. Every
# run is evaluated at target costs 0 and 40 with the target return of each task's best safe
# episode. Results and verdicts: docs/results.md, "Why the multi-task Transformers ignored
# their cost target".
#   GEODT_DATA=/path/to/data geodt study run studies/car-decisive.yaml --jobs 2
version: 1
name: car-decisive
description: state normalisation, initialisation and warm-up of multi-task CDT on the Car family.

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
seeds: [0, 1, 2]

evaluation:
  episodes: 5
  seeds: [0, 1, 2]
  envs: 15
  checkpoint: last
  target_costs: [0, 40]
  target_return: safe-max

report:
  format: markdown
