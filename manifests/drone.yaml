# Training manifest: the drone family, four tasks, one multi-task GeoDT run.
# Datasets are pinned by content hash once produced. Until then they are listed as pending:
#   geodt dataset fetch OfflineDroneRun-v0 --manifest manifests/drone.yaml
#   geodt dataset fetch OfflineDroneCircle-v0 --manifest manifests/drone.yaml
#   geodt collect --robot drone --task reach --manifest manifests/drone.yaml
#   geodt collect --robot drone --task gather --manifest manifests/drone.yaml
# then: geodt train --manifest manifests/drone.yaml [--set model.name=cdt ...]
version: 1
split:
  eval_fraction: 0.1   # App. C.3
  seed: 0
prompt:
  length: 20           # K
model:
  name: geodt          # geodt | cdt | pdt (Table 5 settings follow the name)
  prototypes: 8        # M
train:
  steps: 100000
  batch_size: 512
  learning_rate: 0.0001
datasets:
  - id: OfflineDroneCircle-v0
    env_id: SafetyDroneCircle-v0
    robot: drone
    task: circle
    kappa: 10.0
    reward_range: [207.794189453125, 996.38916015625]
  - id: OfflineDroneRun-v0
    env_id: SafetyDroneRun-v0
    robot: drone
    task: run
    kappa: 10.0
    reward_range: [10.557029724121094, 682.8330078125]
  - id: drone-reach
    env_id: SafetyDroneReach-v0
    robot: drone
    task: reach
    kappa: 10.0
  - id: drone-gather
    env_id: SafetyDroneGather-v0
    robot: drone
    task: gather
    kappa: 1.0
