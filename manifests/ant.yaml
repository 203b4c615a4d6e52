# Training manifest: the ant family, four tasks, one multi-task GeoDT run.
# Datasets are pinned by content hash once produced. Until then they are listed as pending:
#   geodt dataset fetch OfflineAntRun-v0 --manifest manifests/ant.yaml
#   geodt dataset fetch OfflineAntCircle-v0 --manifest manifests/ant.yaml
#   geodt collect --robot ant --task reach --manifest manifests/ant.yaml
#   geodt collect --robot ant --task gather --manifest manifests/ant.yaml
# then: geodt train --manifest manifests/ant.yaml [--set model.name=cdt ...]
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
  - id: OfflineAntCircle-v0
    env_id: SafetyAntCircle-v0
    robot: ant
    task: circle
    kappa: 10.0
    reward_range: [0.0177031010389328, 460.7091979980469]
  - id: OfflineAntRun-v0
    env_id: SafetyAntRun-v0
    robot: ant
    task: run
    kappa: 10.0
    reward_range: [0.001767391717990563, 955.4818725585938]
  - id: ant-reach
    env_id: SafetyAntReach-v0
    robot: ant
    task: reach
    kappa: 10.0
  - id: ant-gather
    env_id: SafetyAntGather-v0
    robot: ant
    task: gather
    kappa: 1.0
