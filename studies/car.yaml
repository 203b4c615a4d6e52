# The Car family: its four collected datasets (docs/datasets.md; DSRL's Run and Circle files
# cannot be fetched here), GeoDT, CDT and Prompt-DT with 3 seeds each, the four Table 2 ablations
# of GeoDT, Table 1's step-based baselines (BCQ-L, CPQ, LSPC, SoftMod, FISOR, O3SRL, BC-All,
# BC-Safe), the single-task references of TSRS, and evaluation with 3 seeds x 5 episodes at kappa. Results: docs/results.md.
#   GEODT_DATA=/path/to/data geodt study run studies/car.yaml --jobs 2
# (the data root holds the four Car datasets of manifests/collected.yaml, each made by its
# command in docs/datasets.md; --backend ray runs on RAY_ADDRESS if set)
version: 1
name: car
description: Car Run, Circle, Reach and Gather; Table 1 and Table 2 methods, TSRS references.

datasets:
  car:
    manifest: manifests/collected.yaml
    ids: [car-run, car-circle, car-reach, car-gather]

# The scale fitted the first whole study (45 runs, their evaluations and the budget sweep) into
# about 3 hours of a 2-core CPU machine (57 runs with the four baselines added since): Table 5's
# models (and their heads, 8/8/1) at half the width (64) and 2 of the 3 layers, a context and prompt of 10 (CDT's Table 5 context), batch 64 and
# 3000 steps: 192k samples per run, 0.4% of Table 5's 100k x 512. Every method gets the same steps and batch; the
# Transformers the learning rate below (5e-4, for the smaller batch), the step-based ones
# OSRL's per-part rates. No checkpoint is chosen: every run is evaluated at its last step.
# Measured on 2026-12-21 (2-core AMD EPYC, mostly --jobs 2): the 98 pieces took about 2 h 40 min
# of wall time in two invocations; a multi-task Transformer run 160-200 s alone, 200-490 s two
# at a time; an evaluation 50-70 s (hence 3 x 5 episodes: one wave of 15 envs), a sweep ~90 s.
defaults:
  - model.embed_dim=64
  - model.n_layers=2
  - model.context=10
  - prompt.length=10
  - train.gradient_diagnostic=true   # Table 3: per-task gradient conflict, at 10 points
  - train.diagnostic_every=300
scale:
  - train.steps=3000
  - train.batch_size=64
  - train.learning_rate=0.0005
  - train.log_every=100
  - train.checkpoint_every=500
  - train.eval_every=3000            # one held-out (or, for BCQ-L / CPQ, rollout) score, at the end

methods:
  geodt: {model: geodt}
  cdt: {model: cdt}
  pdt: {model: pdt}                # Prompt-DT
  # Table 2: GeoDT without one of its parts (report/labels.py labels them from these settings)
  geodt-no-feasibility: {model: geodt, overrides: [model.feasibility_weighting=false]}
  geodt-no-prototype: {model: geodt, overrides: [model.prototypes=0]}
  geodt-no-decomposition: {model: geodt, overrides: [model.decomposition=false]}
  geodt-no-lgeo: {model: geodt, overrides: [model.lambda_geo=0]}
  # Table 1's step-based baselines (docs/model.md): they read single transitions, ignore the
  # Transformer width settings above
  bcql: {model: bcql}
  cpq: {model: cpq}
  lspc: {model: lspc}
  softmod: {model: softmod}
  fisor: {model: fisor}
  o3srl: {model: o3srl}
  bc-all: {model: bc_all}
  bc-safe: {model: bc_safe}
seeds: [0, 1, 2]

references:                        # each method on each dataset alone, for TSRS and ITBS
  methods: [geodt, cdt, pdt]
  seeds: [0]

evaluation:                        # at (r_max, kappa) of each task, the last checkpoint
  episodes: 5                      # 3 x 5 = 15 per task and run: one wave of the 15 envs
  seeds: [0, 1, 2]
  envs: 15
  checkpoint: last
  sweep:                           # Figure 3: the zero-shot budget sweep of GeoDT and CDT
    costs: "0:40:5"
    episodes: 4
    seeds: [0]
    envs: 20
    methods: [geodt, cdt]

report:
  format: both
  paper: true                      # the paper's Tables 1-3 after ours

resources:                         # --backend ray: per piece; a GPU per training run with CUDA
  cpus: 1
  train_gpus: auto
