"""Lagrange multiplier updates for PPO-Lagrangian.

Both updates take Jc, the mean undiscounted episodic cost of the most recent completed episodes,
measured from the env's raw per-step cost (never a bootstrapped value), and the threshold d, and
return lambda >= 0.

- PID Lagrangian (Stooke et al. 2020): e = Jc - d, I = max(0, I + e), D = max(0, e - e_prev),
  lambda = max(0, Kp e + Ki I + Kd D), lambda_0 = 0, with (Kp, Ki, Kd) = (0.05, 0.005, 0.1):
  FSRL's Kp and Kd, and ten times its Ki. With an update every 2048 steps, FSRL's Ki of 0.0005
  builds the multiplier a converged policy needs only after ~800k steps, and until then the
  cost stays about lambda / Kp above the threshold (measured: docs/collector.md).
  Anti-windup: the integral term Ki I is held at most `integral_limit` (3: a cost weight
  lambda / (1 + lambda) of 0.75 from the integral alone; P and D add to it while the violation
  lasts). Without it one CarRun burst at cost ~180 wound lambda up to 29, and the 200k steps
  after the policy was safe again still ran at cost 0 with lambda above 23 (docs/collector.md).
- Gradient ascent on lambda as OmniSafe's PPO-Lag does it: Adam (betas 0.9 / 0.999, eps 1e-8,
  lr 0.035) on the loss -lambda (Jc - d), then lambda = max(0, lambda); lambda_0 = 0.001. Adam
  moves lambda by about lr per update whatever the size of the violation (plain SGD with the
  same lr moved it by ~3 for a violation of 85).

Either can hold lambda at most `upper_bound` (OmniSafe's `lagrangian_upper_bound`; None: no
bound), so that the reward keeps a weight of at least 1 / (1 + upper_bound) in the policy's loss.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from geodt.collect.defaults import LAGRANGIANS


def bounded(value: float, upper_bound: float | None) -> float:
    """`value` held in [0, upper_bound] (no upper bound when it is None)."""
    value = max(0.0, value)
    return value if upper_bound is None else min(value, upper_bound)


@dataclass
class PIDLagrangian:
    """PID-controlled multiplier; its state is the integral and the previous error."""

    kp: float = 0.05
    ki: float = 0.005
    kd: float = 0.1
    integral_limit: float = 3.0
    upper_bound: float | None = None
    integral: float = 0.0
    previous_error: float = 0.0
    value: float = 0.0

    def update(self, mean_episode_cost: float, threshold: float) -> float:
        error = mean_episode_cost - threshold
        self.integral = min(max(0.0, self.integral + error), self._integral_bound())
        derivative = max(0.0, error - self.previous_error)
        self.previous_error = error
        raw = self.kp * error + self.ki * self.integral + self.kd * derivative
        self.value = bounded(raw, self.upper_bound)
        return self.value

    def _integral_bound(self) -> float:
        return self.integral_limit / self.ki if self.ki > 0 else float("inf")

    def state_dict(self) -> dict:
        return {"kind": "pid", **asdict(self)}


@dataclass
class GradientLagrangian:
    """Multiplier moved by Adam ascent on the constraint violation; its state is Adam's."""

    lr: float = 0.035
    upper_bound: float | None = None
    value: float = 0.001
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    first_moment: float = 0.0
    second_moment: float = 0.0
    steps: int = 0

    def update(self, mean_episode_cost: float, threshold: float) -> float:
        gradient = threshold - mean_episode_cost  # of the loss -lambda (Jc - d)
        self.steps += 1
        self.first_moment = self.beta1 * self.first_moment + (1 - self.beta1) * gradient
        self.second_moment = self.beta2 * self.second_moment + (1 - self.beta2) * gradient ** 2
        first = self.first_moment / (1 - self.beta1 ** self.steps)
        second = self.second_moment / (1 - self.beta2 ** self.steps)
        self.value = bounded(self.value - self.lr * first / (second ** 0.5 + self.eps),
                             self.upper_bound)
        return self.value

    def state_dict(self) -> dict:
        return {"kind": "gradient", **asdict(self)}


Multiplier = PIDLagrangian | GradientLagrangian
MULTIPLIERS = dict(zip(LAGRANGIANS, (PIDLagrangian, GradientLagrangian), strict=True))


def make_multiplier(kind: str, upper_bound: float | None = None) -> Multiplier:
    """A fresh multiplier of the named kind (`pid` or `gradient`), held at most `upper_bound`."""
    if kind not in MULTIPLIERS:
        raise ValueError(f"lagrangian {kind!r}; expected one of {', '.join(MULTIPLIERS)}")
    return MULTIPLIERS[kind](upper_bound=upper_bound)


def multiplier_from_state(state: dict) -> Multiplier:
    """Rebuild a multiplier saved with `state_dict()`."""
    fields = dict(state)
    return MULTIPLIERS[fields.pop("kind")](**fields)
