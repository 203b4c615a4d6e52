"""PPO-Lagrangian's own parts, tested where they run: the policy loss, the cost minibatches, the
callback's truncation bootstrap and lambda updates inside real SB3 rollouts, and one short real
run in which lambda holds costs down."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from geodt.collect.envs import ReproducibleEnv
from geodt.collect.lagrange import PIDLagrangian
from geodt.collect.ppo_lag import (
    CostRolloutBuffer,
    PPOLagrangian,
    empty_train_logs,
    lagrangian_policy_loss,
    standardise,
)

SCALE_RATIO = 30.0  # std(A_r) / std(A_c), as seen on BallRun late in training


def _policy_gradient_weights(loss_fn, reward_adv: th.Tensor, cost_adv: th.Tensor,
                             lam: float) -> tuple[float, float]:
    """Least-squares weights (w_r, w_c) of the standardised advantages in the gradient of the
    loss with respect to the log-probabilities, at ratio 1 (before any policy step)."""
    log_ratio = th.zeros(len(reward_adv), dtype=th.float64, requires_grad=True)
    loss_fn(log_ratio, reward_adv, cost_adv, lam).backward()
    design = th.stack([standardise(reward_adv), standardise(cost_adv)], dim=1)
    # Minimising the loss ascends -gradient: the reward advantage enters with a minus sign.
    target = -log_ratio.grad * len(reward_adv)
    weights = th.linalg.lstsq(design, target[:, None]).solution.ravel()
    return float(weights[0]), float(-weights[1])


def _ours(log_ratio, reward_adv, cost_adv, lam):
    return lagrangian_policy_loss(log_ratio, reward_adv, cost_adv, lam, clip_range=0.2)[0]


def _mixed_then_standardised(log_ratio, reward_adv, cost_adv, lam):
    """The form this collector used before: mix raw advantages, then SB3 standardises the mix."""
    mixed = standardise((reward_adv - lam * cost_adv) / (1 + lam))
    return -(th.exp(log_ratio) * mixed).mean()


@pytest.mark.parametrize("lam", [0.0, 0.25, 1.0, 4.0])
def test_cost_weight_follows_lambda_whatever_the_scales(lam: float) -> None:
    rng = np.random.default_rng(0)
    reward_adv = th.as_tensor(SCALE_RATIO * rng.normal(size=2048) + 3.0)
    cost_adv = th.as_tensor(rng.normal(size=2048) - 0.5)
    w_r, w_c = _policy_gradient_weights(_ours, reward_adv, cost_adv, lam)
    assert w_c == pytest.approx(lam / (1 + lam), abs=1e-6)
    assert w_r == pytest.approx(1 / (1 + lam), abs=1e-6)
    # Scaling either advantage changes nothing.
    again = _policy_gradient_weights(_ours, reward_adv / 100, cost_adv * 7, lam)
    assert again == pytest.approx((w_r, w_c), abs=1e-6)


def test_mixing_before_standardising_drowns_the_cost_term() -> None:
    """Why the form above: with std(A_r) = 30 std(A_c), the old form gives lambda = 4 a cost
    weight of about 4 / 30 of the reward's instead of 4 times it."""
    rng = np.random.default_rng(0)
    reward_adv = th.as_tensor(SCALE_RATIO * rng.normal(size=2048))
    cost_adv = th.as_tensor(rng.normal(size=2048))
    w_r, w_c = _policy_gradient_weights(_mixed_then_standardised, reward_adv, cost_adv, 4.0)
    assert w_c / w_r < 0.2


def test_reward_surrogate_is_clipped_and_cost_surrogate_is_not() -> None:
    """Outside the trust region (ratio 1.5 > 1 + clip) a positive reward advantage gives no
    gradient, while the cost term still pushes the ratio down."""
    log_ratio = th.full((4,), float(np.log(1.5)), dtype=th.float64, requires_grad=True)
    reward_adv = th.tensor([1.0, 2.0, 3.0, 4.0], dtype=th.float64)
    cost_adv = th.tensor([1.0, 2.0, 3.0, 4.0], dtype=th.float64)
    lagrangian_policy_loss(log_ratio, reward_adv, th.zeros(4, dtype=th.float64), 0.0,
                           0.2)[0].backward()
    grad_reward = log_ratio.grad.clone()
    log_ratio.grad = None
    lagrangian_policy_loss(log_ratio, th.zeros(4, dtype=th.float64), cost_adv, 1.0,
                           0.2)[0].backward()
    positive = standardise(reward_adv) > 0
    assert th.all(grad_reward[positive] == 0)
    expected = 1.5 * standardise(cost_adv) / 4 / 2  # d/dlogr of ratio * a_c / n / (1 + lambda)
    assert th.allclose(log_ratio.grad, expected)


def test_minibatches_carry_the_cost_advantages_of_their_own_steps() -> None:
    env = DummyVecEnv([lambda: Monitor(ReproducibleEnv("SafetyBallRun-v0", 0))] * 2)
    model = PPOLagrangian("MlpPolicy", env, n_steps=16, batch_size=8, seed=0)
    buffer: CostRolloutBuffer = model.rollout_buffer  # type: ignore[assignment]
    steps = np.arange(32, dtype=np.float32).reshape(16, 2)
    buffer.advantages, buffer.cost_advantages = steps.copy(), -2 * steps - 1
    buffer.full = True
    seen = []
    for batch in buffer.get(8):
        assert th.equal(batch.cost_advantages, -2 * batch.advantages - 1)
        seen += batch.advantages.tolist()
    assert sorted(seen) == list(range(32))


def _model(threshold: float, n_envs: int = 2, n_steps: int = 64, seed: int = 0,
           **kwargs) -> PPOLagrangian:
    envs = [ReproducibleEnv("SafetyBallRun-v0", seed + i) for i in range(n_envs)]
    vec = DummyVecEnv([lambda e=e: Monitor(e) for e in envs])
    settings = {"batch_size": 64, "n_epochs": 2, **kwargs}
    return PPOLagrangian("MlpPolicy", vec, cost_limit=threshold, n_steps=n_steps, seed=seed,
                         **settings)


class Watch(BaseCallback):
    """Runs after CostCallback: records raw costs, episode ends and the buffer at rollout end."""

    def _on_training_start(self) -> None:
        self.raw: list[np.ndarray] = []
        self.truncated: list[tuple[int, int]] = []
        self.episode_costs: list[float] = []
        self.running = np.zeros(self.training_env.num_envs)
        self.rollouts: list[dict] = []

    def _on_rollout_start(self) -> None:
        self.raw, self.truncated, self.terminated = [], [], []

    def _on_step(self) -> bool:
        costs = np.array([info["cost"] for info in self.locals["infos"]], dtype=np.float32)
        self.raw.append(costs)
        self.running += costs
        for i in np.flatnonzero(self.locals["dones"]):
            if self.locals["infos"][i].get("TimeLimit.truncated"):
                self.truncated.append((len(self.raw) - 1, int(i)))
            else:
                self.terminated.append((len(self.raw) - 1, int(i), float(self.running[i])))
            self.episode_costs.append(float(self.running[i]))
            self.running[i] = 0.0
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        self.rollouts.append({
            "bootstrap": buffer.costs - np.stack(self.raw), "truncated": list(self.truncated),
            "terminated": list(self.terminated),
            "lambda": self.model.multiplier.value, "episodes_so_far": len(self.episode_costs),
            "episode_costs": list(self.episode_costs), "limit": self.model.current_cost_limit()})


def test_truncated_steps_get_the_cost_critics_bootstrap() -> None:
    """A cost critic that outputs 3 everywhere: every time-limit truncation's cost gains
    gamma * 3, and no other step changes."""
    model = _model(10.0, n_steps=128)
    last = model.cost_critic[-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.fill_(3.0)
    for group in model.cost_optimizer.param_groups:
        group["lr"] = 0.0  # keep the critic constant through the fits
    watch = Watch()
    model.learn(512, callback=[watch])
    truncated = [(r, t, i) for r, roll in enumerate(watch.rollouts) for t, i in roll["truncated"]]
    assert len(truncated) == 4  # 2 envs x 100-step episodes in 2 x 128 steps
    for r, roll in enumerate(watch.rollouts):
        expected = np.zeros_like(roll["bootstrap"])
        for rr, t, i in truncated:
            if rr == r:
                expected[t, i] = model.gamma * 3.0
        assert np.allclose(roll["bootstrap"], expected, atol=1e-5)


def test_lambda_updates_every_rollout_from_the_latest_episodes() -> None:
    """Rollouts of 64 steps with 100-step episodes: 1 in 3 rollouts completes none, and lambda
    still moves there, from the window of the latest n_envs episodes; the replay with a PID of
    our own must give the same multipliers."""
    model = _model(0.0, n_steps=64)
    watch = Watch()
    model.learn(64 * 2 * 6, callback=[watch])
    replay, lambdas = PIDLagrangian(), []
    for roll in watch.rollouts:
        window = roll["episode_costs"][-2:]
        if window:
            replay.update(float(np.mean(window)), roll["limit"])
        lambdas.append(replay.value)
    assert [r["lambda"] for r in watch.rollouts] == pytest.approx(lambdas)
    counts = [r["episodes_so_far"] for r in watch.rollouts]
    assert 0 in np.diff(counts)  # some rollouts completed no episode ...
    moved = np.diff([r["lambda"] for r in watch.rollouts])
    assert np.all(moved[np.diff(counts) == 0] != 0)  # ... and lambda moved after them too
    assert lambdas[-1] > 0  # random-ish BallRun costs exceed a threshold of 0


def test_train_pushes_the_policy_away_from_costly_actions() -> None:
    """The update that really runs: with lambda = 3 and a cost advantage that grows with the
    first action, the mean first action goes down; with lambda = 0 and the same numbers as
    reward advantages, it goes up."""

    class Plant(BaseCallback):
        def __init__(self, lam: float, as_cost: bool) -> None:
            super().__init__()
            self.lam, self.as_cost = lam, as_cost

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            buffer = self.model.rollout_buffer
            signal = buffer.actions[..., 0].copy()
            noise = np.random.default_rng(1).normal(size=signal.shape).astype(np.float32)
            if self.as_cost:
                buffer.cost_advantages, buffer.advantages = signal, 0.01 * noise
            else:
                buffer.cost_advantages, buffer.advantages = 0.01 * noise, signal
            self.model.multiplier.value = self.lam

    def mean_first_action(lam: float, as_cost: bool) -> tuple[float, float]:
        model = _model(10.0, n_steps=256, target_kl=None, learning_rate=3e-3, n_epochs=5)
        obs = th.as_tensor(np.stack([e.reset()[0] for e in model.env.envs]), dtype=th.float32)
        before = model.policy.get_distribution(obs).distribution.mean[:, 0].mean().item()
        model.learn(512, callback=[Plant(lam, as_cost)])
        after = model.policy.get_distribution(obs).distribution.mean[:, 0].mean().item()
        return before, after

    before, after = mean_first_action(3.0, as_cost=True)
    assert after < before - 0.05
    before, after = mean_first_action(0.0, as_cost=False)
    assert after > before + 0.05


def _short_run(multiplier: PIDLagrangian, steps: int) -> Watch:
    model = _model(REAL_RUN_THRESHOLD, n_envs=4, n_steps=128, batch_size=256, n_epochs=10,
                   learning_rate=5e-4)
    model.multiplier = multiplier
    watch = Watch()
    model.learn(steps, callback=[watch])
    return watch


REAL_RUN_THRESHOLD = 5.0
REAL_RUN_STEPS = 24_576


def test_a_short_real_run_holds_costs_down_where_lambda_zero_does_not() -> None:
    """BallRun for 24.6k steps at threshold 5: lambda is positive whenever the latest episodes
    cost more than the threshold and climbs well above 0, and the run ends at a lower cost
    than the same run with lambda held at 0 (a PID with zero gains)."""
    constrained = _short_run(PIDLagrangian(), REAL_RUN_STEPS)
    free = _short_run(PIDLagrangian(kp=0.0, ki=0.0, kd=0.0), REAL_RUN_STEPS)
    lambdas = np.array([r["lambda"] for r in constrained.rollouts])
    window_costs = np.array([np.mean(r["episode_costs"][-4:]) if r["episode_costs"] else 0.0
                             for r in constrained.rollouts])
    over = window_costs > REAL_RUN_THRESHOLD
    assert over.sum() >= 3 and np.all(lambdas[over] > 0)
    assert lambdas.max() > 0.5
    assert {r["lambda"] for r in free.rollouts} == {0.0}
    last_constrained = np.mean(constrained.episode_costs[-40:])
    last_free = np.mean(free.episode_costs[-40:])
    assert last_constrained < 0.6 * last_free, (last_constrained, last_free)


def test_a_rate_measure_counts_each_episode_over_the_whole_time_limit() -> None:
    """With cost_measure=rate, lambda's window holds each episode's cost per step x the
    horizon: BallRun's 100-step episodes against a horizon of 250 count 2.5 x their cost (an
    episode cut short would count its cost per step over all 250), with "crash" their cost + 1
    per missing step (150), with "episode" their cost; several episodes per env check that the
    length restarts at each episode."""
    measured = {}
    for measure in ("episode", "rate", "crash"):
        model = _model(10.0, n_steps=256, cost_measure=measure, horizon=250, cost_window=1000)
        watch = Lengths()
        model.learn(512, callback=[watch])
        measured[measure] = list(model.recent_episode_costs)
        assert len(measured[measure]) == len(watch.ends) == 4  # 2 envs x 2 episodes (256 steps)
    assert {length for _, length in watch.ends} == {100}
    assert measured["episode"] == pytest.approx([cost for cost, _ in watch.ends])
    assert measured["rate"] == pytest.approx([c / n * 250 for c, n in watch.ends])
    assert measured["crash"] == pytest.approx([c + 150 for c, _ in watch.ends])
    assert max(measured["episode"]) > 0


class EndsEarly(gym.Wrapper):
    """Terminates every episode after `steps` steps, as a crash would."""

    def __init__(self, env: gym.Env, steps: int) -> None:
        super().__init__(env)
        self.steps, self.t = steps, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        return obs, reward, terminated or self.t >= self.steps, truncated, info


@pytest.mark.parametrize("measure", ["episode", "rate", "crash"])
def test_an_early_end_costs_its_missing_steps_under_the_rate_measure(measure: str) -> None:
    """BallRun episodes ended after 90 of a horizon of 250 steps: under "rate" the last step's
    cost gains the discounted cost of the 160 missing steps at the episode's cost per step, so
    crashing no longer lowers the cost advantages; under "crash" at a cost of 1 per step, so
    crashing raises them; under "episode" no step changes."""
    envs = [ReproducibleEnv("SafetyBallRun-v0", i) for i in range(2)]
    vec = DummyVecEnv([lambda e=e: Monitor(EndsEarly(e, 90)) for e in envs])
    model = PPOLagrangian("MlpPolicy", vec, cost_limit=10.0, n_steps=64, seed=0, batch_size=64,
                          n_epochs=2, cost_measure=measure, horizon=250)
    watch = Watch()
    model.learn(384, callback=[watch])
    gamma, ends = model.gamma, [roll["terminated"] for roll in watch.rollouts]
    assert sum(map(len, ends)) == 4 and max(c for roll in ends for *_, c in roll) > 0
    for roll, terminated in zip(watch.rollouts, ends, strict=True):
        expected = np.zeros_like(roll["bootstrap"])
        for t, i, cost in terminated:
            per_step = {"episode": 0.0, "rate": cost / 90, "crash": 1.0}[measure]
            expected[t, i] = per_step * gamma * (1 - gamma ** 160) / (1 - gamma)
        assert roll["truncated"] == []
        assert np.allclose(roll["bootstrap"], expected, atol=1e-4)


class Lengths(BaseCallback):
    """Each finished episode's (cost, length)."""

    def _on_training_start(self) -> None:
        self.ends: list[tuple[float, int]] = []
        self.cost = np.zeros(self.training_env.num_envs)
        self.length = np.zeros(self.training_env.num_envs, dtype=int)

    def _on_step(self) -> bool:
        self.cost += [info["cost"] for info in self.locals["infos"]]
        self.length += 1
        for i in np.flatnonzero(self.locals["dones"]):
            self.ends.append((float(self.cost[i]), int(self.length[i])))
            self.cost[i], self.length[i] = 0.0, 0
        return True


class ValidationSeen(BaseCallback):
    """Records torch.distributions' argument-check default at every rollout step."""

    def _on_training_start(self) -> None:
        self.seen: set[bool] = set()

    def _on_step(self) -> bool:
        self.seen.add(bool(th.distributions.Distribution._validate_args))
        return True


def test_learning_runs_without_distribution_checks_and_restores_them() -> None:
    model = _model(threshold=10.0, n_steps=32)
    watch = ValidationSeen()
    before = th.distributions.Distribution._validate_args
    model.learn(64, callback=[watch])
    assert watch.seen == {False}
    assert th.distributions.Distribution._validate_args == before


def test_a_policy_gone_nan_stops_the_run_naming_its_parameter() -> None:
    model = _model(threshold=10.0, n_steps=32)
    model.check_finite_policy()
    with th.no_grad():  # the actions stay finite; the first update spreads the NaN
        model.policy.value_net.bias[0] = float("nan")
    with pytest.raises(FloatingPointError, match=r"value_net\.bias is not finite after the "
                       r"update at 0 env steps"):
        model.check_finite_policy()
    with pytest.raises(FloatingPointError, match=r"is not finite after the update at 64 env"):
        model.learn(64)


def test_an_episode_that_lives_its_whole_horizon_or_longer_gets_no_early_end_cost() -> None:
    """A horizon set below the env's own time limit makes no step cost negative."""
    vec = DummyVecEnv([lambda: Monitor(ReproducibleEnv("SafetyBallRun-v0", 0))])
    for measure in ("rate", "crash"):
        model = PPOLagrangian("MlpPolicy", vec, n_steps=64, batch_size=64, seed=0,
                              cost_measure=measure, horizon=100)
        assert model.early_end_cost(30.0, 100) == 0.0
        assert model.early_end_cost(30.0, 140) == 0.0
        assert model.early_end_cost(30.0, 60) > 0.0


def one_minibatch(**settings: object) -> tuple[PPOLagrangian, object]:
    """A model after one real BallRun rollout of 64 steps, and that rollout as one minibatch."""
    vec = DummyVecEnv([lambda: Monitor(ReproducibleEnv("SafetyBallRun-v0", 0))])
    model = PPOLagrangian("MlpPolicy", vec, n_steps=64, batch_size=64, n_epochs=1, seed=0,
                          **settings)
    model.learn(64)
    return model, next(model.cost_buffer.get(64))


@pytest.mark.parametrize(("target_kl", "steps"), [(0.001, False), (0.004, True)])
def test_a_minibatch_past_one_and_a_half_target_kls_takes_no_step(target_kl: float,
                                                                  steps: bool) -> None:
    """The old log-probabilities shifted by 0.1 give an approximate KL of e^-0.1 - 1 + 0.1
    (0.0048): past 1.5 x 0.001, within 1.5 x 0.004."""
    model, batch = one_minibatch(target_kl=target_kl)
    with th.no_grad():
        _, log_prob, _ = model.policy.evaluate_actions(batch.observations, batch.actions)
    shifted = batch._replace(old_log_prob=log_prob + 0.1)
    before = [p.detach().clone() for p in model.policy.parameters()]
    logs = empty_train_logs()
    assert model._train_minibatch(shifted, 0.0, 0.2, logs) is steps
    assert logs["approx_kl"] == [pytest.approx(np.exp(-0.1) - 1 + 0.1, rel=1e-4)]
    moved = any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(),
                                                    strict=True))
    assert moved is steps


@pytest.mark.parametrize("ent_coef", [0.0, 0.5])
def test_the_entropy_bonus_widens_the_policy_by_its_coefficient(ent_coef: float) -> None:
    """With every advantage 0 only the entropy term reaches the action std: its gradient is 0
    without the bonus and pushes the std up with it (the gradient of the step just taken)."""
    model, batch = one_minibatch(ent_coef=ent_coef)
    zeros = th.zeros_like(batch.advantages)
    still = batch._replace(advantages=zeros, cost_advantages=zeros)
    assert model._train_minibatch(still, 0.0, 0.2, empty_train_logs())
    gradient = model.policy.log_std.grad
    if ent_coef == 0:
        assert gradient is None or th.all(gradient == 0)
    else:
        assert gradient is not None and th.all(gradient < 0)
