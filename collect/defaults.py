"""The collector's defaults that the command line shows too (light to import: no torch)."""

DEFAULT_STEPS = 1_000_000  # env steps per run
# Share of each run's steps whose episodes the merged dataset leaves out: the near-random
# policies of the first updates (see docs/collector.md, "Warm-up and reward range").
DEFAULT_WARMUP = 0.05
DEFAULT_N_STEPS = 256  # rollout length per env between updates
DEFAULT_ENVS = 8  # envs per run
DEFAULT_LEARNING_RATE = 5e-4  # PPO's Adam, policy and value function (FSRL's PPO-Lag)
DEFAULT_GAMMA = 0.99  # PPO's discount of rewards and costs (FSRL's)
LAGRANGIANS = ("pid", "gradient")  # lambda's update rules (collect/lagrange.py), the default first
# What an episode counts as in lambda's update (collect/ppo_lag.py), the default first.
COST_MEASURES = ("episode", "rate", "crash")
