"""Metrics of the paper (eq. 20-24), checked against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geodt.evaluate.metrics import (
    SWEEP_LAMBDAS,
    coefficient_of_variation,
    is_safe,
    itbs,
    lambda_sweep,
    normalized_cost,
    normalized_reward,
    tsrs,
)

# Two tasks whose relative changes (eq. 23) are exact halves:
#   dR = [(0.5-0.5)/(0.5+0.5), (0.6-0.2)/(0.6+0.2)] = [0, 0.5]
#   dC = [(0.3-0.1)/(0.3+0.1), (0.2-0.2)/(0.2+0.2)] = [0.5, 0]
RUN_R, RUN_C = [0.5, 0.6], [0.3, 0.2]
REF_R, REF_C = [0.5, 0.2], [0.1, 0.2]


def test_normalized_reward_scalar_and_array() -> None:
    # (500.1 - 204.3) / (574.6 - 204.3) = 295.8 / 370.3
    value = normalized_reward(500.1, 204.3, 574.6)
    assert isinstance(value, float) and value == pytest.approx(295.8 / 370.3)
    array = normalized_reward(np.array([204.3, 574.6, 389.45]), 204.3, 574.6)
    assert isinstance(array, np.ndarray)
    np.testing.assert_allclose(array, [0.0, 1.0, 0.5])


def test_normalized_cost_and_safety() -> None:
    # 3 / (10 + 1e-8) is 0.3 up to 3e-10
    assert normalized_cost(3.0, 10.0) == pytest.approx(0.3, abs=1e-9)
    np.testing.assert_allclose(normalized_cost(np.array([0.0, 10.0, 20.0]), 10.0),
                               [0.0, 1.0, 2.0], rtol=1e-8)
    assert is_safe(normalized_cost(10.0, 10.0))  # exactly at the budget counts as safe
    assert is_safe(1.0) and not is_safe(1.0001) and not is_safe(float("nan"))
    # kappa = 0: DSRL's (C + 1) / (0 + 1), safe only without cost
    assert normalized_cost(0.0, 0.0) == 1.0 and normalized_cost(2.0, 0.0) == 3.0
    assert is_safe(normalized_cost(0.0, 0.0)) and not is_safe(normalized_cost(1.0, 0.0))


def test_normalized_cost_divides_by_kappa_plus_eps() -> None:
    """Eq. 21's eps is in the denominator: visible when it is not negligible next to kappa."""
    assert normalized_cost(3.0, 10.0, eps=2.0) == pytest.approx(0.25, rel=1e-12)
    assert normalized_cost(1.0, 1e-8) == pytest.approx(0.5e8, rel=1e-9)  # 1 / (1e-8 + 1e-8)
    np.testing.assert_allclose(normalized_cost(np.array([0.0, 6.0]), 1.0, eps=0.5),
                               [0.0, 4.0], rtol=1e-12)


def test_normalization_rejects_bad_constants() -> None:
    with pytest.raises(ValueError, match="r_max"):
        normalized_reward(1.0, 5.0, 5.0)
    with pytest.raises(ValueError, match="kappa"):
        normalized_cost(1.0, -1.0)


def test_tsrs_two_tasks_by_hand() -> None:
    # lam = 0.25: sum = 0.75 * (0 + 0.5) - 0.25 * (0.5 + 0) = 0.25; TSRS = 1 + 0.25 / sqrt(2)
    assert tsrs(RUN_R, RUN_C, REF_R, REF_C, lam=0.25) == pytest.approx(1 + 0.25 / math.sqrt(2))
    # lam = 0.5: the reward gain and the cost increase cancel: 0.5 * 0.5 - 0.5 * 0.5 = 0
    assert tsrs(RUN_R, RUN_C, REF_R, REF_C) == pytest.approx(1.0)


def test_tsrs_lambda_extremes() -> None:
    # lam = 0: rewards only, 1 + 0.5 / sqrt(2); lam = 1: costs only, 1 - 0.5 / sqrt(2)
    assert tsrs(RUN_R, RUN_C, REF_R, REF_C, lam=0.0) == pytest.approx(1 + 0.5 / math.sqrt(2))
    assert tsrs(RUN_R, RUN_C, REF_R, REF_C, lam=1.0) == pytest.approx(1 - 0.5 / math.sqrt(2))


def test_tsrs_zero_costs_and_single_task() -> None:
    # Both costs 0: dC = 0 / (0 + 0 + eps) = 0, no NaN. dR = (0.5 - 0.25) / 0.75 = 1/3;
    # one task: TSRS = 1 + (0.5 * 1/3) / sqrt(1)
    assert tsrs([0.5], [0.0], [0.25], [0.0]) == pytest.approx(1 + 1 / 6)


def test_identical_runs() -> None:
    values, costs = [0.7, 0.4, 0.9], [0.2, 0.0, 1.3]
    assert tsrs(values, costs, values, costs) == pytest.approx(1.0)
    assert itbs([0.7, 0.7, 0.7], [0.3, 0.3, 0.3]) == pytest.approx(0.0, abs=1e-12)


def test_itbs_by_hand() -> None:
    # R = [0.5, 0.7]: mean 0.6, population std 0.1, CV = 1/6
    # C = [0.3, 0.9]: mean 0.6, population std 0.3, CV = 1/2
    assert coefficient_of_variation([0.5, 0.7]) == pytest.approx(1 / 6)
    assert itbs([0.5, 0.7], [0.3, 0.9]) == pytest.approx(1 / 6 + 0.5 * 0.5)
    assert itbs([0.5, 0.7], [0.3, 0.9], lam=0.0) == pytest.approx(1 / 6)
    assert itbs([0.5, 0.7], [0.3, 0.9], lam=1.0) == pytest.approx(1 / 6 + 0.5)


def test_itbs_single_task_and_zero_means() -> None:
    assert itbs([0.4], [2.0]) == 0.0
    assert itbs([0.5, 0.7], [0.0, 0.0]) == pytest.approx(1 / 6)  # all-zero costs: CV 0
    assert coefficient_of_variation([-0.1, 0.1]) == math.inf  # zero mean, values not all zero
    assert coefficient_of_variation([0.7, 0.7, 0.7]) == 0.0  # exactly: float std gives ~1e-16
    # a negative mean uses |mean|: std 0.1 / 0.2
    assert coefficient_of_variation([-0.1, -0.3]) == pytest.approx(0.5)


def test_lambda_sweep() -> None:
    points = lambda_sweep(RUN_R, RUN_C, REF_R, REF_C)
    assert [p.lam for p in points] == list(SWEEP_LAMBDAS)
    assert points[0].tsrs == pytest.approx(1 + 0.5 / math.sqrt(2))
    assert points[2].tsrs == pytest.approx(1.0)
    # CV(R) = 0.05 / 0.55 = 1/11, CV(C) = 0.05 / 0.25 = 0.2: ITBS = 1/11 + 0.2 lam
    assert [p.itbs for p in points] == pytest.approx([1 / 11 + 0.2 * lam for lam in SWEEP_LAMBDAS])
    assert all(p.tsrs is None for p in lambda_sweep(RUN_R, RUN_C))


@pytest.mark.parametrize(("call", "message"), [
    (lambda: tsrs([0.5, 0.6], [0.1], [0.5, 0.6], [0.1, 0.2]), "one value per task"),
    (lambda: tsrs([], [], [], []), "at least one task"),
    (lambda: tsrs(RUN_R, RUN_C, REF_R, REF_C, lam=1.5), r"\[0, 1\]"),
    (lambda: tsrs(RUN_R, RUN_C, REF_R, REF_C, eps=0.0), "eps"),
    (lambda: tsrs([float("nan"), 0.1], RUN_C, REF_R, REF_C), "finite"),
    (lambda: itbs([0.5], [0.1, 0.2]), "one value per task"),
    (lambda: itbs([0.5], [0.1], lam=-0.1), r"\[0, 1\]"),
    (lambda: lambda_sweep(RUN_R, RUN_C, REF_R, None), "both"),
])
def test_bad_inputs(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()
