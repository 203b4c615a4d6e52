# Training manifest: the car family, four tasks, one multi-task GeoDT run.
# Datasets are pinned by content hash once produced. Until then they are listed as pending:
#   geodt dataset fetch OfflineCarRun-v0 --manifest manifests/car.yaml
#   geodt dataset fetch OfflineCarCircle-v0 --manifest manifests/car.yaml
#   geodt collect --robot car --task reach --manifest manifests/car.yaml
#   geodt collect --robot car --task gather --manifest manifests/car.yaml
# then: geodt train --manifest manifests/car.yaml [--set model.name=cdt ...]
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
  - id: OfflineCarCircle-v0
    env_id: SafetyCarCircle-v0
    robot: car
    task: circle
    kappa: 10.0
    reward_range: [3.484419822692871, 534.3060913085938]
  - id: OfflineCarRun-v0
    env_id: SafetyCarRun-v0
    robot: car
    task: run
    kappa: 10.0
    reward_range: [204.28726196289062, 574.6533203125]
  - id: car-reach
    env_id: SafetyCarReach-v0
    robot: car
    task: reach
    kappa: 10.0
  - id: car-gather
    env_id: SafetyCarGather-v0
    robot: car
    task: gather
    kappa: 1.0
