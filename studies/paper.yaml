# The paper's scale: Table 5 (batch 512, 100k steps, learning rate 1e-4), Car and Ball, every
# method of Tables 1 and 2 with 3 seeds, single-task references with 3 seeds, evaluation with
# 3 seeds x 20 episodes at kappa, and the zero-shot budget sweep of Figure 3 (20 budgets).
# geodt study run studies/paper.yaml --backend ray    (a GPU per training run when CUDA is there)
version: 1
name: paper
description: Tables 1, 2, 12-15, TSRS/ITBS and Figure 3 on Car and Ball at Table 5's scale.

datasets:
  car:
    manifest: manifests/car.yaml
  ball:
    manifest: manifests/ball.yaml

scale:                             # Table 5
  - train.steps=100000
  - train.batch_size=512
  - train.learning_rate=0.0001

methods:
  geodt: {model: geodt}
  cdt: {model: cdt}
  pdt: {model: pdt}
  geodt-no-feasibility: {model: geodt, overrides: [model.feasibility_weighting=false]}
  geodt-no-prototype: {model: geodt, overrides: [model.prototypes=0]}
  geodt-no-decomposition: {model: geodt, overrides: [model.decomposition=false]}
  geodt-no-lgeo: {model: geodt, overrides: [model.lambda_geo=0]}
  # Table 1's step-based baselines (docs/model.md): they read single transitions, ignore the
  # Transformer width settings above, and choose best.pt by rollouts (train.select=rollout)
  bcql: {model: bcql}
  cpq: {model: cpq}
  lspc: {model: lspc}
  softmod: {model: softmod}
  fisor: {model: fisor}
  o3srl: {model: o3srl}
  bc-all: {model: bc_all}
  bc-safe: {model: bc_safe}
seeds: [0, 1, 2]

references:
  methods: [geodt, cdt, pdt]       # seeds: the study's

evaluation:
  episodes: 20
  seeds: [0, 1, 2]
  envs: 20
  sweep:
    costs: "0:40:20"
    episodes: 5
    methods: [geodt, cdt, pdt]

report:
  format: both
  lam: 0.5

resources:
  cpus: 1
  train_gpus: auto
