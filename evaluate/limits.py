"""Bounds of what one `geodt eval` may ask for, shared by the command and by study files (light:
no torch). Each is far past any useful evaluation; a larger value is a typo that would run for
days or exhaust memory before any episode ends."""

MAX_EPISODES = 10_000  # per eval seed and target: 500x the paper's 20, ~3 h per task at 1 episode/s
MAX_SWEEP_POINTS = 1_000  # budgets (N) of a sweep: 50x Figure 3's 20
MAX_EVAL_SEEDS = 1_000  # seeds of one evaluation: 300x the paper's 3
MAX_ENVS = 1_024  # envs stepped together: each holds a Bullet world (~20 MB)
MAX_ENV_WORKERS = 256  # worker processes stepping envs: 16x a 16-core machine
# The target returns `geodt eval --target-return` (and a study's `evaluation.target_return`)
# take by name: the dataset's largest episode return (r_max, the default) or its best return
# among the episodes that cost at most kappa.
RETURN_TARGETS = ("r-max", "safe-max")
