# `make demo`: the main job end to end on small data, on the CPU, in a few minutes.
# Collects Car Run and Car Circle small, trains a small GeoDT and CDT on both tasks together and
# on each task alone (the single-task references of TSRS), evaluates every run in the real
# environments, runs a small zero-shot budget sweep of the multi-task runs and writes the report.
# Run it with `geodt study run studies/demo.yaml`; everything goes under runs/demo/.
version: 1
name: demo
description: Car Run and Circle, GeoDT and CDT, small enough for a few minutes on 2 cores.
data_root: runs/demo/data          # GEODT_DATA of every piece: the collected data stays here

datasets:
  car:
    manifest: studies/manifests/demo-car.yaml
    collect:                       # each pending dataset: 2 PPO-Lagrangian runs of 24k steps
      thresholds: [10, 40]
      steps: 24000
      envs: 4
      jobs: 2
      # 24k steps are too few for a converged policy to cut at (a plateau) or a cap to choose
      # from: the demo keeps every episode after the warm-up, through the grid filter, with
      # SB3's initial std (the collector's defaults before the recipe of docs/collector.md)
      log_std_init: 0.0
      filter: grid
      cost_max: null
      plateau: null

defaults:                          # every run: Table 5's structure at a small width
  - model.embed_dim=64
  - model.n_layers=2
  - model.n_heads=4
  - model.context=10
scale:                             # a few hundred steps
  - train.steps=300
  - train.batch_size=64
  - train.learning_rate=0.0005
  - train.warmup_steps=50
  - train.log_every=50
  - train.eval_every=100
  - train.checkpoint_every=100

methods:
  geodt: {model: geodt}
  cdt: {model: cdt}
seeds: [0]

references:                        # single-task runs for TSRS and ITBS
  methods: [geodt, cdt]

evaluation:
  episodes: 4
  seeds: [0, 1]
  envs: 8
  sweep:                           # the zero-shot budget sweep (Figure 3) of the multi-task runs
    costs: "0:40:5"
    episodes: 2
    seeds: [0]
    envs: 10

report:
  format: markdown
  lam: 0.5
