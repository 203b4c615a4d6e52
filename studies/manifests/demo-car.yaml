# The datasets of `make demo` (studies/demo.yaml): two Car tasks, collected small by the study.
# Pending until collected; the study pins them in its own copy, runs/demo/manifests/car.yaml.
version: 1
split:
  eval_fraction: 0.1   # App. C.3
  seed: 0
prompt:
  length: 10           # K, shorter than Table 5's 20 to match the demo's context of 10
datasets:
  - id: car-run
    env_id: SafetyCarRun-v0
    robot: car
    task: run
  - id: car-circle
    env_id: SafetyCarCircle-v0
    robot: car
    task: circle
