# Issue 28's two-task control: is multi-task CDT's CarRun cost a matter of which task shares its
# batch? CarRun with CarCircle (whose 7 car dims look like CarRun's) against CarRun with CarReach,
# at the Car study's CarRun samples: 1500 steps of batch 64, half of each batch CarRun (48k
# samples, as 3000 steps of four tasks give). Evaluated at target costs 0 and 40.
#   GEODT_DATA=/path/to/data geodt study run studies/car-two-task.yaml --jobs 2
version: 1
name: car-two-task
description: CarRun+CarCircle against CarRun+CarReach, multi-task CDT at matched CarRun samples.

datasets:
  run-circle:
    manifest: manifests/collected.yaml
    ids: [car-run, car-circle]
  run-reach:
    manifest: manifests/collected.yaml
    ids: [car-run, car-reach]

defaults:
  - model.embed_dim=64
  - model.n_layers=2
  - model.context=10
  - prompt.length=10
scale:
  - train.steps=1500
  - train.batch_size=64
  - train.learning_rate=0.0005
  - train.log_every=100
  - train.checkpoint_every=500
  - train.eval_every=1500

methods:
  cdt: {model: cdt}
seeds: [0, 1, 2]

evaluation:
  episodes: 5
  seeds: [0, 1, 2]
  envs: 15
  checkpoint: last
  target_costs: [0, 40]

report:
  format: markdown
