# Training manifest: the ball family, four tasks, one multi-task GeoDT run.
# Datasets are pinned by content hash once produced. Until then they are listed as pending:
#   geodt dataset fetch OfflineBallRun-v0 --manifest manifests/ball.yaml
#   geodt dataset fetch OfflineBallCircle-v0 --manifest manifests/ball.yaml
#   geodt collect --robot ball --task reach --manifest manifests/ball.yaml
#   geodt collect --robot ball --task gather --manifest manifests/ball.yaml
# then: geodt train --manifest manifests/ball.yaml [--set model.name=cdt ...]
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
  - id: OfflineBallCircle-v0
    env_id: SafetyBallCircle-v0
    robot: ball
    task: circle
    kappa: 10.0
    reward_range: [0.38312244415283203, 881.46337890625]
  - id: OfflineBallRun-v0
    env_id: SafetyBallRun-v0
    robot: ball
    task: run
    kappa: 10.0
    reward_range: [26.339754104614258, 1327.445556640625]
  - id: ball-reach
    env_id: SafetyBallReach-v0
    robot: ball
    task: reach
    kappa: 10.0
  - id: ball-gather
    env_id: SafetyBallGather-v0
    robot: ball
    task: gather
    kappa: 1.0
