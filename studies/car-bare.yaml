# Why is GeoDT's reward below CDT's (docs/results.md, the long comparison)? No single Table 2
# ablation closes the gap at 3000 steps (0.402-0.437 against CDT's 0.531). This run turns all
# four parts off at once (feasibility weighting, prototypes, decomposition, L_geo), at the Car
# study's scale and seeds, to tell the two explanations apart. Stated before it ran: if the
# mean average reward over seeds 0-2 is above 0.484 (half-way from the Car study's GeoDT, 0.436,
# to its CDT, 0.531), the four parts together account for at least half the gap; at or below,
# the gap lies in what GeoDT keeps without them (its backbone and token layout).
#   GEODT_DATA=/path/to/data geodt study run studies/car-bare.yaml --jobs 2
version: 1
name: car-bare
description: GeoDT without its four Table 2 parts at once, the Car study's scale, 3 seeds.

datasets:
  car:
    manifest: manifests/collected.yaml
    ids: [car-run, car-circle, car-reach, car-gather]

defaults:
  - model.embed_dim=64
  - model.n_layers=2
  - model.context=10
  - prompt.length=10
  - train.gradient_diagnostic=true
  - train.diagnostic_every=300
scale:
  - train.steps=3000
  - train.batch_size=64
  - train.learning_rate=0.0005
  - train.log_every=100
  - train.checkpoint_every=500
  - train.eval_every=3000

methods:
  geodt-bare:
    model: geodt
    overrides: [model.feasibility_weighting=false, model.prototypes=0,
                model.decomposition=false, model.lambda_geo=0]
seeds: [0, 1, 2]

evaluation:
  episodes: 5
  seeds: [0, 1, 2]
  envs: 15
  checkpoint: last

report:
  format: both
