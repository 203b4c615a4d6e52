"""Lagrange multiplier updates against hand-computed values, and cost GAE with a truncation."""

from __future__ import annotations

import numpy as np
import pytest

from geodt.collect.lagrange import (
    GradientLagrangian,
    PIDLagrangian,
    make_multiplier,
    multiplier_from_state,
)
from geodt.collect.ppo_lag import gae, linear_schedule


def test_pid_update_by_hand() -> None:
    pid = PIDLagrangian()
    assert (pid.kp, pid.ki, pid.kd) == (0.05, 0.005, 0.1)
    # Jc = 30, d = 10: e = 20, I = 20, D = max(0, 20 - 0) = 20
    assert pid.update(30.0, 10.0) == pytest.approx(0.05 * 20 + 0.005 * 20 + 0.1 * 20)
    # Jc = 25: e = 15, I = 35, D = max(0, 15 - 20) = 0
    assert pid.update(25.0, 10.0) == pytest.approx(0.05 * 15 + 0.005 * 35)
    # Jc = 0: e = -10, I = 25, D = 0 -> 0.05 * -10 + 0.005 * 25 < 0 -> 0
    assert pid.update(0.0, 10.0) == 0.0
    assert (pid.integral, pid.previous_error) == (25.0, -10.0)


def test_lambda_rises_above_threshold_and_falls_to_zero_below() -> None:
    for kind in ("pid", "gradient"):
        multiplier = make_multiplier(kind)
        values = np.array([multiplier.update(40.0, 10.0) for _ in range(20)])
        # (PID's derivative term only acts on the first rise; the integral keeps climbing.)
        assert values.min() > 0 and np.all(np.diff(values[1:]) > 0), kind
        for _ in range(2000):
            multiplier.update(0.0, 10.0)
        assert multiplier.value == 0.0, kind


def test_pid_integral_is_bounded_so_lambda_unwinds_after_a_burst() -> None:
    """CarRun's case: 25 updates at cost 180 (d = 10), then the policy is safe (cost 0)."""
    pid = PIDLagrangian()
    burst = [pid.update(180.0, 10.0) for _ in range(25)]
    # Ki I stops at 3; the proportional term still answers the violation in full.
    assert pid.integral == pytest.approx(3.0 / 0.005)
    assert burst[-1] == pytest.approx(0.05 * 170 + 3.0)
    after = np.array([pid.update(0.0, 10.0) for _ in range(60)])
    # lambda = -0.5 + 0.005 I with I falling by 10 per update: 0 after exactly 50 updates
    # (an unbounded integral of 4250 would hold lambda above 0 for 415).
    assert after[48] > 0.0 and after[49] == pytest.approx(0.0, abs=1e-12)
    assert np.all(after[50:] == 0.0)


def test_pid_integral_never_goes_below_zero() -> None:
    """Safe updates floor the integral at 0, so a later violation gets no negative carry-over."""
    pid = PIDLagrangian()
    for _ in range(5):
        assert pid.update(0.0, 10.0) == 0.0  # e = -10 each time: I stays 0, not -50
    assert (pid.integral, pid.previous_error) == (0.0, -10.0)
    # Jc = 30: e = 20, I = 0 + 20, D = max(0, 20 - (-10)) = 30
    assert pid.update(30.0, 10.0) == pytest.approx(0.05 * 20 + 0.005 * 20 + 0.1 * 30)
    assert pid.integral == 20.0


def test_pid_without_integral_gain_has_no_bound() -> None:
    pid = PIDLagrangian(kp=0.0, ki=0.0, kd=0.0)
    pid.update(1e6, 0.0)
    assert pid.integral == 1e6 and pid.value == 0.0


def test_gradient_update_follows_torch_adam() -> None:
    """OmniSafe's form: Adam (lr 0.035) on the loss -lambda (Jc - d), then lambda >= 0."""
    import torch

    lag = GradientLagrangian()
    param = torch.nn.Parameter(torch.tensor(0.001, dtype=torch.float64))
    adam = torch.optim.Adam([param], lr=0.035)
    for cost in (95.0, 95.0, 40.0, 12.0, 11.0, 60.0, 10.5):
        adam.zero_grad()
        (-param * (cost - 10.0)).backward()
        adam.step()
        with torch.no_grad():
            param.clamp_(min=0.0)
        assert lag.update(cost, 10.0) == pytest.approx(param.item(), rel=1e-9, abs=1e-12)
    # A violation of 85 moves lambda by about lr, not by lr * 85 as plain SGD would.
    first = GradientLagrangian()
    assert first.update(95.0, 10.0) - 0.001 == pytest.approx(0.035, rel=1e-6)
    before = first.value
    # Adam's momentum carries it up for a few updates; a constraint that stays satisfied then
    # brings it down to 0.
    values = [first.update(0.0, 10.0) for _ in range(20)]
    assert values[0] > before and values[-1] == 0.0


def test_an_upper_bound_holds_lambda_and_lets_it_fall_sooner() -> None:
    """`upper_bound` caps lambda for both rules; under it they compute as without it."""
    for kind in ("pid", "gradient"):
        free, held = make_multiplier(kind), make_multiplier(kind, upper_bound=1.5)
        pairs = [(free.update(180.0, 10.0), held.update(180.0, 10.0)) for _ in range(150)]
        assert max(h for _, h in pairs) == 1.5, kind
        assert all(h == min(f, 1.5) for f, h in pairs), kind
        assert pairs[-1][0] > 1.5, kind  # without the bound lambda is above it by then
    # The gradient rule's lambda is its state: held at the bound, it falls below it within 30
    # updates of a constraint that holds, where the free one (at 5.5) is still above 1.5.
    falls = [(free.update(0.0, 10.0), held.update(0.0, 10.0)) for _ in range(30)]
    assert falls[-1][1] < 1.5 < falls[-1][0]
    with_bound = PIDLagrangian(upper_bound=2.0)
    with_bound.update(500.0, 10.0)
    assert with_bound.value == 2.0
    assert multiplier_from_state(with_bound.state_dict()) == with_bound


def test_state_round_trip() -> None:
    pid = PIDLagrangian()
    pid.update(30, 10)
    again = multiplier_from_state(pid.state_dict())
    assert again == pid and again.update(5, 10) == pid.update(5, 10)


def test_a_gradient_multiplier_comes_back_as_itself_with_adams_state() -> None:
    gradient = GradientLagrangian(upper_bound=5.0)
    for cost in (30, 25, 12):
        gradient.update(cost, 10)
    again = multiplier_from_state(gradient.state_dict())
    assert isinstance(again, GradientLagrangian) and again == gradient
    assert again.update(40, 10) == gradient.update(40, 10)


def test_a_rollout_that_ends_on_an_episodes_last_step_bootstraps_nothing_past_it() -> None:
    """`last_dones`: the state after the final step begins a new episode, so its value is not
    the last step's bootstrap."""
    gamma, lam = 0.9, 0.5
    costs = np.array([[1.0], [2.0]], dtype=np.float32)
    values = np.array([[0.5], [1.5]], dtype=np.float32)
    starts = np.array([[1.0], [0.0]], dtype=np.float32)
    last_values = np.array([7.0], dtype=np.float32)
    done, _ = gae(costs, values, starts, last_values, np.array([True]), gamma, lam)
    going, _ = gae(costs, values, starts, last_values, np.array([False]), gamma, lam)
    a1 = 2.0 - 1.5
    assert np.allclose(done[:, 0], [1.0 + gamma * 1.5 - 0.5 + gamma * lam * a1, a1])
    assert going[1, 0] == pytest.approx(2.0 + gamma * 7.0 - 1.5)


def test_cost_gae_with_a_truncation_by_hand() -> None:
    gamma, lam = 0.9, 0.5
    # One env, 4 steps. The episode is truncated after step 1 (its cost already holds the
    # bootstrap gamma * Vc(terminal) = 0.9 * 2.0), a new episode starts at step 2.
    costs = np.array([[1.0], [0.0 + 0.9 * 2.0], [1.0], [0.0]], dtype=np.float32)
    values = np.array([[0.5], [1.0], [0.2], [0.4]], dtype=np.float32)
    starts = np.array([[1.0], [0.0], [1.0], [0.0]], dtype=np.float32)
    last_values, last_dones = np.array([0.3], dtype=np.float32), np.array([False])
    adv, ret = gae(costs, values, starts, last_values, last_dones, gamma, lam)
    d3 = 0.0 + gamma * 0.3 - 0.4
    d2 = 1.0 + gamma * 0.4 - 0.2
    d1 = 1.8 - 1.0  # the next step starts a new episode: no bootstrap through it
    d0 = 1.0 + gamma * 1.0 - 0.5
    a3 = d3
    a2 = d2 + gamma * lam * a3
    a1 = d1
    a0 = d0 + gamma * lam * a1
    assert np.allclose(adv[:, 0], [a0, a1, a2, a3])
    assert np.allclose(ret, adv + values)


def test_linear_schedule() -> None:
    limit = linear_schedule(5.0, 100.0)
    assert (limit(0.0), limit(0.5), limit(1.0), limit(2.0)) == (5.0, 52.5, 100.0, 100.0)
