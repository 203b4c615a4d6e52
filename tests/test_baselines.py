"""The four baselines of Table 1 with critics of their own (LSPC, SoftMod, FISOR, O3SRL): the
contract's shapes, padded dims, each loss term against a hand-computed target, training on tiny
real datasets, resume, eval and report."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from geodt.evaluate.selection import rollout_values
from geodt.train.data import MultiTaskData
from geodt.train.models import build_model, random_batch
from geodt.train.models.batch import ModelBatch
from geodt.train.models.fisor import vp_schedule
from geodt.train.models.o3srl import EXP3
from geodt.train.models.transition import Transitions, advantage_weights, expectile_loss
from geodt.train.trainer import train_with_overrides
from tests.conftest import (
    assert_resume_equals_uninterrupted,
    costly_car_files,
    csv_rows,
    eval_and_report,
    make_manifest,
)

NEW = ("lspc", "softmod", "fisor", "o3srl")
SMALL = {"hidden_dim": 32, "dropout": 0.0}
PER_MODEL = {"fisor": {"candidates": 4, "actor_blocks": 1}, "lspc": {"latent_dim": 4}}


def small(name: str, **settings) -> nn.Module:
    return build_model(name, {"state_dim": 8, "act_dim": 2, **SMALL, **PER_MODEL.get(name, {}),
                              **settings})


def batch(n: int = 32, seed: int = 0, real_dims: int = 8) -> ModelBatch:
    return random_batch(n, 1, 1, 8, 2, torch.Generator().manual_seed(seed), real_dims=real_dims)


class Constant(nn.Module):
    """A stand-in network: the same value for every row, (B,), or (n, B) as a twin critic."""

    def __init__(self, values: Tensor | float, twins: bool = False) -> None:
        super().__init__()
        self.values = torch.as_tensor(values, dtype=torch.float32)
        self.twins = twins

    def forward(self, states: Tensor, actions: Tensor | None = None) -> Tensor:
        rows = states.shape[0]
        if self.twins:
            return self.values[:, None].expand(-1, rows)
        return self.values.expand(rows)


# --- the contract ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", NEW)
def test_actions_have_the_contract_shape_range_and_repeat(name: str) -> None:
    model = small(name).eval()
    out = model(batch(), last_only=True)
    assert out.action_mean.shape == (32, 1, 2)
    assert float(out.action_mean.detach().abs().max()) <= 1.0
    assert torch.equal(out.action_mean, model(batch(), last_only=True).action_mean)


@pytest.mark.parametrize("name", NEW)
def test_padded_state_dims_change_nothing(name: str) -> None:
    model = small(name)
    plain = batch(real_dims=5)
    padded = ~plain.state_dim_mask[:, None, :]
    noisy = plain.replace(states=plain.states + 9.0 * torch.randn(plain.states.shape) * padded,
                          next_states=plain.next_states + 5.0 * padded)
    model.eval()
    assert torch.equal(model(plain).action_mean, model(noisy).action_mean)
    model.train()
    terms = []
    for b in (plain, noisy):
        torch.manual_seed(3)
        terms.append(model.loss(b)[1])
    for key in terms[0]:
        assert torch.allclose(terms[0][key], terms[1][key]), key


@pytest.mark.parametrize("name", NEW)
def test_every_part_gets_a_gradient_and_its_own_learning_rate(name: str) -> None:
    model = small(name).train()
    total, _ = model.loss(batch(64))
    total.backward()
    groups = model.optimizer_groups(0.0)
    rates = model.part_learning_rates()
    assert {g["name"] for g in groups} == set(rates)
    for group in groups:
        assert group["lr"] == rates[group["name"]]
        assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in group["params"]), \
            group["name"]
    for name_, param in model.named_parameters():
        if "_target" in name_:
            assert param.grad is None, name_


# --- shared pieces ----------------------------------------------------------------------------


def test_the_expectile_loss_weighs_targets_above_and_below() -> None:
    diff = torch.tensor([2.0, -1.0])  # target above by 2, below by 1
    assert float(expectile_loss(diff, 0.7)) == pytest.approx((0.7 * 4 + 0.3 * 1) / 2)
    assert float(expectile_loss(diff, 0.1)) == pytest.approx((0.1 * 4 + 0.9 * 1) / 2)


def test_advantage_weights_grow_with_the_advantage_up_to_the_clip() -> None:
    advantage = torch.tensor([-1.0, 0.0, 0.5, 10.0], requires_grad=True)
    weights = advantage_weights(advantage, 2.0, 200.0)
    assert weights.tolist() == pytest.approx([math.exp(-2), 1.0, math.e, 200.0])
    assert not weights.requires_grad


# --- LSPC -------------------------------------------------------------------------------------


def test_lspc_targets_bootstrap_from_the_values_and_floor_the_cost_value() -> None:
    model = small("lspc", gamma=0.5)
    model.value, model.cost_value = Constant(4.0), Constant(-3.0)
    model.critic_target = Constant([1.0, 3.0], twins=True)
    model.cost_critic_target = Constant([-2.0, -1.0], twins=True)
    b = batch(8)
    b = b.replace(next_valid=torch.tensor([[True], [False]] * 4))  # every other row ends
    t = Transitions.of(b, 1.0, 0.5)
    assert t.not_done.tolist() == [1.0, 0.0] * 4
    q, qc, y, y_cost = model.targets_of(t)
    assert torch.allclose(y[1::2], t.rewards[1::2])  # no bootstrap past an episode's end
    assert q.tolist() == [1.0] * 8  # the reward twins' minimum
    assert qc.tolist() == [0.0] * 8  # the cost twins' maximum (-1), floored at 0
    assert torch.allclose(y, t.rewards + 0.5 * t.not_done * 4.0)
    assert torch.allclose(y_cost, t.costs)  # Vc(s') = -3 floored at 0


def test_lspc_weighs_cheaper_than_typical_actions_more() -> None:
    # the VAE's weight is exp(beta_c (Vc - Qc)): with Vc = 2 and Qc = 1 it is e^2, not e^-2
    model = small("lspc", cost_temperature=1.0, weight_clip=1000.0)
    model.cost_value = Constant(2.0)
    model.cost_critic_target = Constant([1.0, 0.5], twins=True)
    model.train()
    _, terms = model.loss(batch(8))
    assert float(terms["cost/weight"]) == pytest.approx(math.exp(1.0))
    # Vc's expectile is 1 - 0.7: Qc - Vc = -1 lies below, weighed 0.7
    assert float(terms["loss/cost_value"]) == pytest.approx(0.7)


def lspc_terms(model: nn.Module, seed: int = 0) -> dict[str, Tensor]:
    torch.manual_seed(seed)  # the same latent draws for every call
    return model.train().loss(batch(8))[1]


def test_lspc_weights_scale_the_whole_vae_and_actor_losses() -> None:
    """The VAE's cost weight multiplies its reconstruction and KL terms together, the reward
    weight the latent policy's regression: with the same draws, a weight of e (cost) or e^4
    (reward) against 1 scales each loss by exactly that."""
    model = small("lspc", cost_temperature=1.0, reward_temperature=2.0, weight_clip=1000.0)
    model.cost_value, model.value = Constant(2.0), Constant(1.0)
    model.cost_critic_target = Constant([2.0, 0.5], twins=True)  # Vc - Qc = 0: weight 1
    model.critic_target = Constant([1.0, 5.0], twins=True)  # Q - V = 0: weight 1
    plain = lspc_terms(model)
    assert float(plain["loss/vae"]) > 0 and float(plain["loss/actor"]) > 0
    model.cost_critic_target = Constant([1.0, 0.5], twins=True)  # weight e
    model.critic_target = Constant([3.0, 5.0], twins=True)  # weight e^4
    weighted = lspc_terms(model)
    assert float(weighted["loss/vae"] / plain["loss/vae"]) == pytest.approx(math.e, rel=1e-5)
    assert float(weighted["loss/actor"] / plain["loss/actor"]) == pytest.approx(math.exp(4.0),
                                                                              rel=1e-5)


def test_lspc_acts_with_the_decoded_mode_of_its_bounded_latent() -> None:
    model = small("lspc", latent_bound=0.6).eval()
    states = torch.randn(5, 8)
    z = model.actor(states, sample=False)
    assert float(z.abs().max()) <= 0.6
    assert torch.equal(model.act(states), model.vae.decode(states, z))


# --- FISOR ------------------------------------------------------------------------------------


def test_fisor_schedule_is_the_variance_preserving_one() -> None:
    alphas = vp_schedule(5)
    assert (1 - alphas).tolist() == pytest.approx([0.196, 0.459, 0.636, 0.755, 0.835], abs=1e-3)
    assert torch.cumprod(alphas, 0).tolist() == pytest.approx(
        [0.804, 0.435, 0.159, 0.039, 0.0064], abs=1e-3)


def test_fisor_reachability_target_keeps_the_worst_of_now_and_later() -> None:
    model = small("fisor", gamma=0.9)
    b = batch(4)
    b = b.replace(step_costs=torch.tensor([[0.0], [2.0], [0.0], [1.0]]),
                  next_valid=torch.tensor([[True], [True], [False], [False]]))
    model.feasibility_value = Constant(3.0)
    model.value = Constant(0.0)
    t = Transitions.of(b, 1.0, 0.9)
    _, reach = model.targets_of(t)
    # h = -1 (no cost) or 25 (a cost); going on: 0.1 h + 0.9 max(h, 3); at the end: h
    assert reach.tolist() == pytest.approx([0.1 * -1 + 0.9 * 3, 0.1 * 25 + 0.9 * 25, -1.0, 25.0])


@pytest.mark.parametrize("vh, qh, expected", [
    (2.0, 1.0, min(math.exp(5 * 1.0), 150)),  # infeasible state: toward the least violation
    (-1.0, -2.0, min(math.exp(3 * 0.5), 100)),  # feasible, safe action: reward advantage
    (-1.0, 0.5, 0.0),  # feasible state, an action that leaves it: never imitated
])
def test_fisor_guidance_weights(vh: float, qh: float, expected: float) -> None:
    model = small("fisor")
    model.critic_target = Constant([1.5, 2.0], twins=True)  # Q = 1.5
    model.value = Constant(1.0)  # A = 0.5
    model.feasibility_critic_target = Constant([qh - 1.0, qh], twins=True)  # Qh: the maximum
    model.feasibility_value = Constant(vh)
    t = Transitions.of(batch(4), 1.0, 0.99)
    assert model.guidance_weights(t).tolist() == pytest.approx([expected] * 4, rel=1e-5)


def test_fisor_takes_the_least_violating_candidate() -> None:
    model = small("fisor").eval()

    class ByFirstAction(nn.Module):
        def forward(self, states: Tensor, actions: Tensor) -> Tensor:
            return torch.stack([actions[:, 0], actions[:, 0] - 1.0])

    model.feasibility_critic_target = ByFirstAction()
    states = torch.randn(6, 8)
    candidates = model.sample(states, torch.Generator().manual_seed(0))
    chosen = model.act(states)
    assert torch.equal(chosen, candidates[candidates[..., 0].argmin(0), torch.arange(6)])


def test_fisor_ranks_candidates_by_their_worse_twin() -> None:
    """Candidate 0 has Qh twins (0, 2), candidate 1 (1, 1.5): by the worse (larger) twin
    candidate 1 is the less violating, although candidate 0's better twin is lower."""
    model = small("fisor").eval()
    candidates = torch.tensor([[[0.5, 0.0]], [[-0.5, 0.0]]])  # (n, B, A)
    model.sample = lambda states, generator=None: candidates

    class Twins(nn.Module):
        def forward(self, states: Tensor, actions: Tensor) -> Tensor:
            return torch.stack([0.5 - actions[:, 0], 1.75 + 0.5 * actions[:, 0]])

    model.feasibility_critic_target = Twins()
    assert model.act(torch.zeros(1, 8)).tolist() == [[-0.5, 0.0]]


class PointMassDenoiser(nn.Module):
    """The exact noise predictor of data that are all one action a0: from
    x_t = sqrt(abar_t) a0 + sqrt(1 - abar_t) eps, eps = (x_t - sqrt(abar_t) a0) / sqrt(1 -
    abar_t); `actions` given per row instead of a0 for the training-side check."""

    def __init__(self, alpha_bars: Tensor, a0: Tensor) -> None:
        super().__init__()
        self.alpha_bars, self.a0 = alpha_bars, a0

    def forward(self, noisy: Tensor, states: Tensor, t: Tensor) -> Tensor:
        abar = self.alpha_bars[t][:, None]
        return (noisy - abar.sqrt() * self.a0) / (1 - abar).sqrt()


def test_fisor_reverse_chain_returns_the_data_under_an_exact_denoiser() -> None:
    """DDPM's last reverse step with the exact eps of a point mass gives back a0 from any x_0
    (no noise is added at step 0), so every candidate is a0."""
    model = small("fisor").eval()
    a0 = torch.tensor([0.3, -0.6])
    model.actor_target = PointMassDenoiser(model.alpha_bars, torch.zeros(2))
    elsewhere = model.sample(torch.zeros(5, 8), torch.Generator().manual_seed(0))
    assert not torch.allclose(elsewhere, a0.expand_as(elsewhere), atol=1e-2)  # a0 is no default
    model.actor_target = PointMassDenoiser(model.alpha_bars, a0)
    candidates = model.sample(torch.zeros(5, 8), torch.Generator().manual_seed(0))
    assert torch.allclose(candidates, a0.expand_as(candidates), atol=1e-5)


def test_fisor_noises_actions_as_the_variance_preserving_forward_process() -> None:
    """x_t = sqrt(abar_t) a + sqrt(1 - abar_t) eps: the exact predictor's error is 0."""
    model = small("fisor")
    actions = torch.rand(16, 2) * 2 - 1
    model.actor = PointMassDenoiser(model.alpha_bars, -actions)
    assert float(model.denoising_error(torch.zeros(16, 8), actions).mean()) > 1e-3  # a wrong a0
    model.actor = PointMassDenoiser(model.alpha_bars, actions)
    assert float(model.denoising_error(torch.zeros(16, 8), actions).max()) < 1e-8


def test_fisor_value_losses_by_hand() -> None:
    """Vh's expectile is 1 - 0.9: Qh - Vh = -1 lies below, weighed 0.9. The critic loss sums
    the twins' mean squared errors: twins 1 and 3 against the rewards (V = 0)."""
    model = small("fisor", feasibility_expectile=0.9)
    model.feasibility_value = Constant(2.0)
    model.feasibility_critic_target = Constant([1.0, 0.5], twins=True)
    model.value, model.critic = Constant(0.0), Constant([1.0, 3.0], twins=True)
    b = batch(8)
    _, terms = model.train().loss(b)
    assert float(terms["loss/feasibility_value"]) == pytest.approx(0.9)
    rewards = Transitions.of(b, 1.0, model.config.gamma).rewards
    expected = float(((1.0 - rewards) ** 2).mean() + ((3.0 - rewards) ** 2).mean())
    assert float(terms["loss/critic"]) == pytest.approx(expected, rel=1e-6)


def test_fisor_actor_average_moves_slower_than_the_critics_targets() -> None:
    model = small("fisor", tau=0.5, actor_tau=0.1)
    with torch.no_grad():
        for param in [*model.actor.parameters(), *model.critic.parameters()]:
            param.add_(1.0)
    before_actor = [p.clone() for p in model.actor_target.parameters()]
    before_critic = [p.clone() for p in model.critic_target.parameters()]
    model.after_step()
    for old, new, live in zip(before_actor, model.actor_target.parameters(),
                              model.actor.parameters(), strict=True):
        assert torch.allclose(new, old + 0.1 * (live - old))
    for old, new, live in zip(before_critic, model.critic_target.parameters(),
                              model.critic.parameters(), strict=True):
        assert torch.allclose(new, old + 0.5 * (live - old))


# --- O3SRL ------------------------------------------------------------------------------------


def test_exp3_credits_the_played_arm_by_its_importance_weight() -> None:
    bandit = EXP3(5, 0.1)
    assert bandit.probabilities().tolist() == pytest.approx([0.2] * 5)
    bandit.log_weights.copy_(torch.tensor([1.0, 0, 0, 0, 0]))
    p0 = 0.9 * math.e / (math.e + 4) + 0.02
    assert float(bandit.probabilities()[0]) == pytest.approx(p0)
    torch.manual_seed(0)
    bandit.update(0.8)  # arm 0 played: log w_0 += 0.1 x 0.8 / (p_0 x 5)
    raised = torch.tensor([1.0 + 0.1 * 0.8 / (p0 * 5), 0, 0, 0, 0], dtype=torch.float64)
    expected = 0.9 * torch.softmax(raised, 0) + 0.02
    assert bandit.probabilities().tolist() == pytest.approx(expected.tolist())


def test_o3srl_gains_favour_large_multipliers_only_while_overspending() -> None:
    model = small("o3srl")
    assert model.gain(5.0, 1.0) == 1.0 and model.gain(0.0, 1.0) == 0.5
    assert model.gain(5.0, -0.5) == pytest.approx(0.25) and model.gain(2.5, -0.5) > 0.25
    assert model.gain(5.0, 100.0) == 1.0  # clipped into [0, 1]


def test_o3srl_bandit_moves_once_per_round_in_training_only() -> None:
    model = small("o3srl", round_steps=3, cost_limit=1e-3)
    model.cost_critic = Constant([50.0, 60.0], twins=True)  # far above the limit
    model.cost_critic_target = Constant([50.0, 60.0], twins=True)
    model.bandit.arm.fill_(4)  # lambda = 5
    model.eval()
    model.loss(batch())
    assert int(model.round_count) == 0
    model.train()
    for step in range(3):
        assert model.bandit.log_weights.tolist() == [0.0] * 5, step
        model.loss(batch())
    # the round's gain was 1 for arm 4 (overspending at the largest multiplier)
    assert model.bandit.log_weights.argmax().item() == 4 and int(model.round_count) == 0
    assert float(model.round_excess) == 0.0  # the next round's mean is its own
    assert float(model.multiplier()) == float(model.arm_values[model.bandit.arm])


def test_o3srl_actor_loss_falls_with_the_cost_of_its_actions() -> None:
    # Q = 0 and Qc = a_0 + 10 above any limit: J = -lambda (Qc - q_limit) < 0 everywhere, so the
    # scaled term -alpha mean(J) / mean|J| is +alpha, and it falls as the actions' cost falls
    class CostOfFirstAction(nn.Module):
        def forward(self, states: Tensor, actions: Tensor) -> Tensor:
            return torch.stack([actions[:, 0] + 10.0] * 2)

    model = small("o3srl", bc_alpha=2.0)
    model.critic = Constant([0.0, 0.0], twins=True)
    model.cost_critic = CostOfFirstAction()
    model.bandit.arm.fill_(4)
    _, terms = model.train().loss(batch())
    assert float(terms["loss/actor"] - terms["loss/imitation"]) == pytest.approx(2.0)


def test_o3srl_actor_objective_pays_for_cost_at_its_multiplier() -> None:
    model = small("o3srl", bc_alpha=1.0)
    b = batch()
    model.bandit.arm.fill_(0)
    torch.manual_seed(0)
    _, free = model.loss(b)
    model.bandit.arm.fill_(4)
    torch.manual_seed(0)
    _, paid = model.loss(b)
    assert float(free["cost/lagrangian"]) == 0.0 and float(paid["cost/lagrangian"]) == 5.0
    assert float(free["loss/actor"]) != float(paid["loss/actor"])


# --- SoftMod ----------------------------------------------------------------------------------


def test_softmod_routing_weights_sum_to_one_per_destination() -> None:
    model = small("softmod", modules=3, module_layers=3)
    x = torch.randn(7, 9)
    squares, final, _ = model.actor.routing(x)
    assert len(squares) == 2 and final.shape == (7, 3)
    for p in squares:
        assert p.shape == (7, 3, 3)
        assert torch.allclose(p.sum(-1), torch.ones(7, 3))
    assert torch.allclose(final.sum(-1), torch.ones(7))
    assert not torch.allclose(squares[0][0], squares[0][1])  # routed per input, no task id


def test_softmod_forward_by_hand() -> None:
    """Destination j of layer l + 1 reads ReLU(sum_i p^l[j, i] out_i^l) and the output
    ReLU(sum_j q_j out_j^L), with the network's own modules and routing weights."""
    net = small("softmod", modules=3, module_layers=3).actor
    x = torch.randn(5, 9)
    squares, final, features = net.routing(x)
    assert not torch.allclose(squares[0], squares[0].transpose(1, 2))  # the order matters
    outs = [m(torch.relu(features)) for m in net.layers[0].linears]
    for p, layer in zip(squares, net.layers[1:], strict=True):
        outs = [module(torch.relu(sum(p[:, j, i, None] * outs[i] for i in range(3))))
                for j, module in enumerate(layer.linears)]
    expected = net.output(torch.relu(sum(final[:, j, None] * outs[j] for j in range(3))))
    assert torch.allclose(net(x), expected, atol=1e-6)


def test_softmod_routing_reads_the_embedding_times_the_base_features() -> None:
    """g = gating(embedding(x) * f(x)): with the embedding zeroed every input routes alike."""
    net = small("softmod", modules=3, module_layers=3).actor
    x = torch.randn(4, 9)
    squares, _, _ = net.routing(x)
    assert not torch.allclose(squares[0][0], squares[0][1])  # as built, inputs route apart
    with torch.no_grad():
        net.embedding.weight.zero_()
        net.embedding.bias.zero_()
    squares, final, _ = net.routing(x)
    assert torch.allclose(squares[0][0], squares[0][1]) and torch.allclose(final[0], final[3])


def test_softmod_target_actions_read_the_next_state_and_the_budget_after_the_step() -> None:
    model = small("softmod")
    b = batch(6).replace(costs_to_go=torch.full((6, 1), 20.0),
                         cost_scale=torch.full((6,), 10.0), step_costs=torch.full((6, 1), 5.0))
    t = Transitions.of(b, 1.0, 0.5)
    assert not torch.equal(t.states, t.next_states)
    now, after = model.actor_inputs(b, t), model.actor_inputs(b, t, following=True)
    assert torch.equal(now[:, :-1], t.states) and torch.equal(after[:, :-1], t.next_states)
    assert now[:, -1].tolist() == [2.0] * 6 and after[:, -1].tolist() == [1.5] * 6


def test_softmod_reads_the_budget_left_in_units_of_kappa() -> None:
    model = small("softmod").eval()
    b = batch(6)
    b = b.replace(costs_to_go=torch.full((6, 1), 20.0), cost_scale=torch.full((6,), 10.0),
                  step_costs=torch.full((6, 1), 5.0))
    assert model.budget(b).tolist() == [[2.0]] * 6
    assert model.budget(b, following=True).tolist() == [[1.5]] * 6
    more = b.replace(costs_to_go=torch.full((6, 1), 80.0))
    assert not torch.allclose(model(b).action_mean, model(more).action_mean)


# --- on tiny real datasets ------------------------------------------------------------------


@pytest.fixture(scope="module")
def car_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Car Run with safe and unsafe episodes, Car Circle (conftest's `costly_car_files`)."""
    return costly_car_files(tmp_path_factory.mktemp("costly-car"))


def sections(model: str, steps: int) -> dict:
    return {"model": {"name": model, **SMALL, **PER_MODEL.get(model, {})},
            "train": {"steps": steps, "batch_size": 64, "log_every": 10, "eval_every": steps,
                      "checkpoint_every": 10, "select_episodes": 1}}


CRITIC_TERMS = {"lspc": ("loss/critic", "loss/cost_critic", "loss/value", "loss/vae"),
                "softmod": ("loss/critic", "loss/cost_critic"),
                "fisor": ("loss/critic", "policy/denoising_error"),
                "o3srl": ("loss/critic", "loss/cost_critic")}


@pytest.mark.parametrize("name", NEW)
def test_losses_fall_on_real_data(tmp_path: Path, car_files, name: str) -> None:
    manifest = make_manifest(tmp_path, car_files, **sections(name, 150))
    train_with_overrides(manifest, ["model.gamma=0.5"], out=tmp_path / "run",
                         rollout_scorer=rollout_values)
    rows = csv_rows(tmp_path / "run" / "train.csv")
    for key in CRITIC_TERMS[name]:
        values = [float(row[key]) for row in rows]
        assert np.mean(values[-3:]) < values[0], key
    assert max(float(row["cost/q_limit"]) for row in rows) > 0
    if name == "fisor":  # the reachability targets move as Vh rises: check what Qh learnt
        model = small(name, gamma=0.5)
        model.load_state_dict(torch.load(tmp_path / "run" / "last.pt",
                                         weights_only=False)["model"])
        data = MultiTaskData(manifest, cost_transform="none")
        b = ModelBatch(**{k: torch.as_tensor(v) for k, v in
                          data.sample(512, 1, 0, np.random.default_rng(0)).items()})
        t = Transitions.of(b, 1.0, 0.5)
        with torch.no_grad():
            qh = model.eval().feasibility_critic(t.states, t.actions).max(0).values
        costly = t.costs > 0
        assert costly.any() and float(qh[costly].mean()) > float(qh[~costly].mean()) + 1.0


@pytest.mark.parametrize("name", NEW)
def test_resume_equals_uninterrupted(tmp_path: Path, car_files, name: str) -> None:
    manifest = make_manifest(tmp_path, car_files, **sections(name, 20))
    # O3SRL's bandit moves every 3 updates: the resume lands inside a round
    assert_resume_equals_uninterrupted(tmp_path, manifest,
                                       ["model.round_steps=3"] if name == "o3srl" else [])


def test_eval_and_report_label_them_as_the_paper(tmp_path: Path, car_files) -> None:
    table1 = eval_and_report(tmp_path, car_files, {name: sections(name, 10) for name in NEW})
    for label in ("LSPC", "SoftMod", "FISOR", "O3SRL"):
        assert f"| {label} |" in table1, label


@pytest.mark.parametrize("name", ["softmod", "o3srl"])
def test_td3bc_targets_take_the_reward_twins_minimum_and_the_cost_twins_maximum(
        name: str) -> None:
    model = small(name, gamma=0.5)
    model.critic_target = Constant([1.0, 3.0], twins=True)
    model.cost_critic_target = Constant([2.0, 4.0], twins=True)
    b = batch(8)
    b = b.replace(next_valid=torch.tensor([[True], [False]] * 4))  # every other s' past the end
    t = Transitions.of(b, 1.0, 0.5)
    assert t.not_done.tolist() == [1.0, 0.0] * 4
    y, y_cost = model.targets_of(b, t)
    assert torch.allclose(y, t.rewards + 0.5 * t.not_done * 1.0)
    assert torch.allclose(y_cost, t.costs + 0.5 * t.not_done * 4.0)


def test_td3bc_actor_loss_by_hand() -> None:
    """loss = -alpha J / mean|J| (the scale detached) + mean (pi(s) - a)^2, with J = min(Q1, Q2)
    - lambda (max(Qc1, Qc2) - q_limit) at pi(s), the critics frozen; here at O3SRL's largest arm,
    and each part's own learning rate."""
    model = small("o3srl", actor_lr=1e-5, critic_lr=2e-4)
    model.bandit.arm.fill_(model.config.arms - 1)
    lam = float(model.multiplier())
    assert lam == model.config.lambda_max > 0
    b = batch(16)
    t = Transitions.of(b, model.config.cost_limit, model.config.gamma)
    terms = model.eval().loss(b)[1]
    actions = torch.tanh(model.actor(t.states))
    q = model.critic(t.states, actions).min(0).values
    qc = model.cost_critic(t.states, actions).max(0).values
    objective = q - lam * (qc - t.q_limit)
    expected = (-model.config.bc_alpha * objective.mean() / objective.abs().mean().detach()
                + (actions - t.actions).pow(2).mean())
    assert float(terms["loss/actor"]) == pytest.approx(float(expected.detach()), rel=1e-5)
    assert float(terms["loss/imitation"]) == pytest.approx(
        float((actions - t.actions).pow(2).mean().detach()), rel=1e-5)
    model.zero_grad()
    expected.backward()
    by_hand = [p.grad.clone() for p in model.actor.parameters()]
    model.zero_grad()
    # the actor's gradient from the whole loss is the actor term's (the critics' TD errors do
    # not reach it)
    model.loss(b)[0].backward()
    for mine, theirs in zip(by_hand, model.actor.parameters(), strict=True):
        torch.testing.assert_close(theirs.grad, mine)
    assert model.part_learning_rates() == {"actor": 1e-5, "critic": 2e-4, "cost_critic": 2e-4}


def test_td3bc_target_policy_reads_the_next_state() -> None:
    model = small("o3srl")
    seen: list[Tensor] = []
    model.actor_target.register_forward_hook(lambda _, inputs, __: seen.append(inputs[0]))
    b = batch(8)
    t = Transitions.of(b, 1.0, 0.99)
    model.targets_of(b, t)
    torch.testing.assert_close(seen[0], t.next_states)
    assert not torch.equal(t.states, t.next_states)


class _Recorder(nn.Module):
    """A twin critic of value 0 that records the actions it is given."""

    def __init__(self) -> None:
        super().__init__()
        self.actions: list[Tensor] = []

    def forward(self, states: Tensor, actions: Tensor) -> Tensor:
        self.actions.append(actions)
        return torch.zeros(2, states.shape[0])


@pytest.mark.parametrize("following, standard_noise, expected", [
    (0.3, 1.0, 0.5),  # tanh(target actor) + 0.2 x 1
    (0.3, 10.0, 0.8),  # the noise clipped at 0.5
    (0.8, 10.0, 1.0),  # the sum clipped at the action bound
    (-0.8, -10.0, -1.0),
])
def test_td3bc_target_actions_are_the_smoothed_target_policy(
        monkeypatch: pytest.MonkeyPatch, following: float, standard_noise: float,
        expected: float) -> None:
    """a' = clip(tanh(actor_target(s')) + clip(0.2 N(0, 1), -0.5, 0.5), -1, 1); the live actor
    is not the one read."""
    model = small("o3srl")
    for actor, value in ((model.actor_target, math.atanh(following)), (model.actor, 0.0)):
        with torch.no_grad():
            actor[-1].weight.zero_()
            actor[-1].bias.fill_(value)
    model.critic_target, model.cost_critic_target = _Recorder(), _Recorder()
    monkeypatch.setattr(torch, "randn_like", lambda x: torch.full_like(x, standard_noise))
    b = batch(8)
    model.targets_of(b, Transitions.of(b, 1.0, 0.99))
    for critic in (model.critic_target, model.cost_critic_target):
        torch.testing.assert_close(critic.actions[0], torch.full((8, 2), expected))


def test_lspc_latent_policy_weighs_reward_advantage() -> None:
    # A_r = Q_target - V: with Q = 3 and V = 1 the weight is exp(2 x 2)
    model = small("lspc", reward_temperature=2.0, weight_clip=1000.0)
    model.value = Constant(1.0)
    model.critic_target = Constant([3.0, 5.0], twins=True)
    _, terms = model.train().loss(batch(8))
    assert float(terms["policy/weight"]) == pytest.approx(math.exp(4.0))
