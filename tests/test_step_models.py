"""The step-based baselines (BC-All, BC-Safe, BCQ-L, CPQ): shapes, masks, the targets and
multipliers they learn with, training on tiny real datasets, resume, and their configuration."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from torch import Tensor

from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.dataset.errors import ManifestError
from geodt.evaluate.selection import rollout_values
from geodt.train.config import DataConfig, resolve
from geodt.train.data import MultiTaskData
from geodt.train.models import build_model, random_batch
from geodt.train.models.batch import ModelBatch
from geodt.train.models.transition import (
    ActionVAE,
    EnsembleCritic,
    PIDMultiplier,
    TransitionConfig,
    Transitions,
    frozen,
    per_step_cost_limit,
)
from geodt.train.trainer import train_with_overrides
from tests.conftest import (
    FULL_THROTTLE,
    TINY_DATA,
    assert_resume_equals_uninterrupted,
    costly_car_files,
    csv_rows,
    eval_and_report,
    make_manifest,
)

STEP_MODELS = ("bc_all", "bcql", "cpq")
SMALL = {"hidden_dim": 32, "dropout": 0.0}
SMALL_VALUE = {**SMALL, "vae_hidden_dim": 32, "samples": 4}


def small(name: str, **settings) -> torch.nn.Module:
    extra = SMALL if name.startswith("bc_") else SMALL_VALUE
    return build_model(name, {"state_dim": 8, "act_dim": 2, **extra, **settings})


def batch(n: int = 32, seed: int = 0, real_dims: int = 8) -> ModelBatch:
    return random_batch(n, 1, 1, 8, 2, torch.Generator().manual_seed(seed), real_dims=real_dims)


@pytest.mark.parametrize("name", STEP_MODELS)
def test_actions_have_the_contract_shape_and_range(name: str) -> None:
    model = small(name).eval()
    out = model(batch(), last_only=True)
    assert out.action_mean.shape == (32, 1, 2)
    assert float(out.action_mean.detach().abs().max()) <= 1.0
    assert torch.equal(out.action_mean, model(batch(), last_only=True).action_mean)  # no draws


@pytest.mark.parametrize("name", STEP_MODELS)
def test_padded_state_dims_change_nothing(name: str) -> None:
    model = small(name)
    plain = batch(real_dims=5)
    noisy = plain.replace(states=plain.states + torch.randn(plain.states.shape) * 9.0
                          * ~plain.state_dim_mask[:, None, :],
                          next_states=plain.next_states + 5.0 * ~plain.state_dim_mask[:, None, :])
    model.eval()
    assert torch.equal(model(plain).action_mean, model(noisy).action_mean)
    model.train()
    results = []
    for b in (plain, noisy):
        torch.manual_seed(3)
        results.append(model.loss(b)[1])
    # the multipliers moved once per call; compare the losses of the same draws
    for key in ("loss/critic", "loss/cost_critic", "loss/vae", "loss/mse"):
        if key in results[0]:
            assert torch.allclose(results[0][key], results[1][key]), key


def test_the_cost_limit_is_spread_over_the_time_limit() -> None:
    limit = per_step_cost_limit(torch.tensor([10.0, 1.0]), 0.99, torch.tensor([200, 500]))
    expected = [10 * (1 - 0.99 ** 200) / 0.01 / 200, (1 - 0.99 ** 500) / 0.01 / 500]
    assert limit.tolist() == pytest.approx(expected)
    assert limit[0].item() == pytest.approx(4.3302, abs=1e-4)


def test_the_pid_multiplier_follows_its_three_terms() -> None:
    pid = PIDMultiplier(0.1, 0.003, 0.001)
    values = [float(pid.update(torch.tensor(e))) for e in (2.0, 2.0, -1.0, -5.0)]
    # e=2: 0.1*2 + 0.003*2 + 0.001*2; e=2: 0.1*2 + 0.003*4; e=-1: 0.003*3; then I = 0
    assert values == pytest.approx([0.208, 0.212, 0.009, 0.0])
    assert float(pid.integral) == 0.0 and float(pid.previous_error) == -5.0


def test_frozen_passes_gradients_to_the_inputs_only() -> None:
    critic = EnsembleCritic(2, TransitionConfig(state_dim=3, act_dim=2, hidden_dim=8))
    actions = torch.randn(4, 2, requires_grad=True)
    frozen(critic, torch.randn(4, 3), actions).sum().backward()
    assert actions.grad is not None and float(actions.grad.abs().sum()) > 0
    assert all(p.grad is None for p in critic.parameters())


def test_each_ensemble_member_is_a_relu_mlp_by_hand() -> None:
    """Member i of the ensemble critic is Linear -> ReLU -> Linear -> ReLU -> Linear on [s, a]
    with its own weights (OSRL's critic), computed here layer by layer."""
    torch.manual_seed(0)
    critic = EnsembleCritic(3, TransitionConfig(state_dim=3, act_dim=2, hidden_dim=8,
                                                dropout=0.0)).eval()
    states, actions = torch.randn(5, 3), torch.randn(5, 2)
    with torch.no_grad():
        got = critic(states, actions)
        for i in range(3):
            x = torch.cat([states, actions], -1)
            for k, layer in enumerate(critic.layers):
                x = x @ layer.weight[i] + layer.bias[i]
                if k < len(critic.layers) - 1:
                    x = torch.relu(x)
            torch.testing.assert_close(got[i], x.squeeze(-1))
    assert got.shape == (3, 5) and not torch.allclose(got[0], got[1])


def test_the_action_vae_by_hand(monkeypatch: pytest.MonkeyPatch) -> None:
    """KL(N(mu, sigma^2) || N(0, 1)) per latent dim is (mu^2 + sigma^2 - 1 - 2 log sigma) / 2;
    the loss decodes the reparameterised z = mu + sigma eps; a training draw of z is clipped to
    [-0.5, 0.5]."""
    vae = ActionVAE(TransitionConfig(state_dim=3, act_dim=2, hidden_dim=8, dropout=0.0),
                    latent_dim=4, width=8, kl_weight=0.5)
    mean, log_std = torch.full((1, 4), 0.5), torch.full((1, 4), math.log(2.0))
    assert float(vae.kl(mean, log_std)) == pytest.approx((0.25 + 4.0 - 1.0 - 2 * math.log(2)) / 2)
    states, actions = torch.randn(6, 3), torch.rand(6, 2) * 2 - 1
    torch.manual_seed(7)
    loss = vae.loss(states, actions)
    torch.manual_seed(7)
    mu, log_sigma = vae.encode(states, actions)
    z = mu + log_sigma.exp() * torch.randn_like(mu)
    expected = ((vae.decode(states, z) - actions).pow(2).mean()
                + 0.5 * vae.kl(mu, log_sigma).mean())
    torch.testing.assert_close(loss, expected)
    vae.train()
    with torch.no_grad():
        clipped = vae.decode(states, torch.full((6, 4), 0.5))
        monkeypatch.setattr(torch, "randn", lambda *shape, **kw: torch.full(shape, 3.0))
        torch.testing.assert_close(vae.decode(states), clipped)


def _constant(critic: torch.nn.Module, values: list[float]) -> None:
    """Make an ensemble critic output values[i] from member i, whatever its input."""
    last = critic.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor(values).view(-1, 1, 1))


def _with_steps(b: ModelBatch, rewards: list[float], costs: list[float],
                valid: list[bool]) -> ModelBatch:
    n = len(rewards)
    return ModelBatch(**{**{k: getattr(b, k)[:n] for k in b.__dataclass_fields__
                            if getattr(b, k) is not None},
                         "step_rewards": torch.tensor(rewards)[:, None],
                         "step_costs": torch.tensor(costs)[:, None],
                         "next_valid": torch.tensor(valid)[:, None]})


def test_bcql_targets_mix_the_twins_and_mask_only_the_reward_at_the_end() -> None:

    model = small("bcql")
    _constant(model.critic_target, [1.0, 3.0])  # 0.75 * 1 + 0.25 * 3 = 1.5
    _constant(model.cost_critic_target, [2.0, 4.0])  # 2.5
    b = _with_steps(batch(), [0.5, 0.5], [1.0, 0.0], [True, False])
    y, y_cost = model.targets_of(Transitions.of(b, 1.0, 0.99))
    assert y.tolist() == pytest.approx([0.5 + 0.99 * 1.5, 0.5])
    assert y_cost.tolist() == pytest.approx([1.0 + 0.99 * 2.5, 0.99 * 2.5])


@pytest.mark.parametrize("cost_value, feasible", [(0.5, True), (50.0, False)])
def test_cpq_worth_nothing_beyond_an_overspending_next_action(cost_value: float,
                                                               feasible: bool) -> None:

    model = small("cpq")
    _constant(model.critic_target, [1.0, 3.0])  # the minimum: 1
    _constant(model.cost_critic_target, [cost_value, cost_value + 1])
    b = _with_steps(batch(), [0.5, 0.5], [1.0, 0.0], [True, False])
    t = Transitions.of(b, 1.0, 0.99)  # cost_scale 2: q_limit = 2 x 0.866
    y, y_cost = model.targets_of(t)
    assert y.tolist() == pytest.approx([0.5 + 0.99 * (1.0 if feasible else 0.0), 0.5])
    assert y_cost.tolist() == pytest.approx([1.0 + 0.99 * cost_value, 0.99 * cost_value])


def test_the_multipliers_rise_while_costs_exceed_the_limit_in_training_only() -> None:
    bcql, cpq = small("bcql"), small("cpq")
    _constant(bcql.cost_critic, [40.0, 50.0])  # far above any per-step limit
    _constant(cpq.cost_critic, [-40.0, -50.0])  # unlikely actions look cheap: alpha grows
    for model, key in ((bcql, "cost/lagrangian"), (cpq, "cost/alpha")):
        model.eval()
        assert float(model.loss(batch())[1][key]) == 0.0
        model.train()
        first = float(model.loss(batch())[1][key])
        terms = model.loss(batch())[1]
        assert 0.0 < first < float(terms[key]), key
    # the multipliers weigh what exceeds the limit: BCQ-L's actor pays lambda x (Qc - limit)
    t = eval_terms(bcql)
    excess = t["cost/q_pi"] - t["cost/q_limit"]
    assert t["loss/actor"] == pytest.approx(-t["policy/q_pi"] + t["cost/lagrangian"] * excess,
                                            rel=1e-5)
    # and CPQ's cost critic is pushed up where unlikely actions look cheap
    t = eval_terms(cpq)
    limit = cpq.config.qc_scale * t["cost/q_limit"]
    assert t["loss/ood_penalty"] == pytest.approx(-t["cost/alpha"] * (t["cost/q_ood"] - limit),
                                                  rel=1e-5)


@pytest.mark.parametrize("acting", [False, True])
def test_cpq_penalty_reaches_the_cost_critic_only_when_asked(acting: bool) -> None:
    """OSRL's loss (the default) takes qc_ood from the target cost critic without a gradient;
    `ood_gradient=true` takes it from the cost critic, whose parameters the penalty then moves."""
    model = small("cpq", **({"ood_gradient": True} if acting else {})).train()
    assert model.config.ood_gradient is acting
    _constant(model.cost_critic, [-40.0, -50.0])
    _constant(model.cost_critic_target, [-40.0, -50.0])
    t = Transitions.of(batch(), model.config.cost_limit, model.config.gamma)
    qc_ood = model.ood_cost(t)
    # the members' minimum (-50) on the quarter of the draws that count as unlikely, 0 elsewhere
    assert float(qc_ood.detach().mean()) == pytest.approx(-50.0 * 0.25)
    assert qc_ood.requires_grad is acting
    if acting:
        qc_ood.mean().backward()
        assert any(float(p.grad.abs().sum()) > 0 for p in model.cost_critic.parameters())


def test_cpq_actor_gains_nothing_from_actions_beyond_the_limit() -> None:
    """The actor maximises mean(1[Qc(s, a) <= q_limit] Q(s, a)): a row whose action is expected
    to overspend adds nothing. Every other row of the batch gets a limit 1000 times lower."""
    model = small("cpq").eval()
    b = batch()
    tight = torch.arange(len(b.cost_scale)) % 2 == 1
    b = replace(b, cost_scale=torch.where(tight, b.cost_scale / 1000, b.cost_scale))
    q_limit = Transitions.of(b, model.config.cost_limit, model.config.gamma).q_limit
    cost_value = float(q_limit.max()) / 2  # above the tight limits, within the others
    _constant(model.cost_critic, [cost_value, cost_value + 1.0])
    _constant(model.critic, [3.0, 4.0])  # every action is worth the members' minimum, 3
    assert torch.equal(q_limit < cost_value, tight) and tight.any()  # infeasible rows
    terms = model.loss(b)[1]
    assert float(terms["cost/within_share"]) == 0.5
    assert float(terms["loss/actor"]) == pytest.approx(-3.0 * 0.5)


class _StateActionCritic(torch.nn.Module):
    """Twin values 10 s_0 + a_0 and 10 s_0 + a_0 + 2 of every (state, action) row, recording
    the rows it was given."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[tuple[Tensor, Tensor]] = []

    def forward(self, states: Tensor, actions: Tensor) -> Tensor:
        self.seen.append((states, actions))
        value = 10 * states[:, 0] + actions[:, 0]
        return torch.stack([value, value + 2.0])


def _set_output(net: torch.nn.Sequential, value: float) -> None:
    """Make an MLP output `value` on every dim, whatever its input."""
    with torch.no_grad():
        net[-1].weight.zero_()
        net[-1].bias.fill_(value)


def test_bcql_targets_take_the_best_target_action_drawn_at_each_next_state(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """y = r + gamma max over the `samples` actions drawn at s' (VAE draw, then the *target*
    perturbation) of the mixed twins 0.75 min + 0.25 max; y_c the same with the cost critics."""
    model = small("bcql")
    k = model.config.samples
    critic, cost_critic = _StateActionCritic(), _StateActionCritic()
    monkeypatch.setattr(model, "critic_target", critic)
    monkeypatch.setattr(model, "cost_critic_target", cost_critic)
    _set_output(model.actor.net, 5.0)  # the live actor: pushes by +phi tanh(5)
    _set_output(model.actor_target.net, -5.0)  # the target: by -phi tanh(5)
    draws = iter(torch.linspace(-0.9, 0.9, 32 * k))
    monkeypatch.setattr(model.vae, "decode", lambda states, z=None: torch.stack(
        [torch.full((2,), float(next(draws))) for _ in range(len(states))]))
    b = _with_steps(batch(), [0.5, 0.25, 0.0], [1.0, 0.0, 2.0], [True, True, True])
    t = Transitions.of(b, 1.0, 0.99)
    y, y_cost = model.targets_of(t)
    states, actions = critic.seen[0]
    shift = -model.config.phi * math.tanh(5.0)
    drawn = torch.linspace(-0.9, 0.9, 32 * k)[:len(states)]
    torch.testing.assert_close(actions[:, 0], (drawn + shift).clamp(-1, 1))
    for row in range(3):
        mine = (states == t.next_states[row]).all(1)
        assert int(mine.sum()) == k
        best = float((10 * states[mine, 0] + actions[mine, 0]).max()) + 0.5  # the twins' mix
        assert float(y[row]) == pytest.approx(t.rewards[row].item() + 0.99 * best, rel=1e-5)
        assert float(y_cost[row]) == pytest.approx(t.costs[row].item() + 0.99 * best, rel=1e-5)


def test_bcql_perturbation_by_hand() -> None:
    """xi(s, a) = clip(a + phi tanh(f([s, a])), -1, 1)."""
    model = small("bcql", phi=0.2)
    _set_output(model.actor.net, 1.0)
    states = torch.zeros(3, 8)
    actions = torch.tensor([[0.0, -0.5], [0.9, 0.95], [-1.0, 1.0]])
    shift = 0.2 * math.tanh(1.0)
    expected = (actions + shift).clamp(-1.0, 1.0)
    torch.testing.assert_close(model.actor(states, actions), expected)
    assert float(expected[1, 1]) == 1.0  # the clip binds there


def test_bcql_actor_pays_for_the_worse_twin_and_leaves_the_vae_alone() -> None:
    """The actor minimises -min(Q1, Q2) + lambda (min(Qc1, Qc2) - q_limit), and the VAE's
    gradient is its own loss's alone: the actor reads the decoded action detached."""
    model = small("bcql")
    _constant(model.critic, [1.0, 3.0])
    terms = eval_terms(model)  # eval: lambda stays at 0
    assert terms["policy/q_pi"] == pytest.approx(1.0)
    assert terms["loss/actor"] == pytest.approx(-1.0)
    model = small("bcql").train()  # critics that read the action
    torch.manual_seed(5)
    model.loss(batch())[0].backward()
    together = [p.grad.clone() for p in model.vae.parameters()]
    model.zero_grad()
    torch.manual_seed(5)
    t = Transitions.of(batch(), model.config.cost_limit, model.config.gamma)
    model.vae.loss(t.states, t.actions).backward()
    for mixed, alone in zip(together, model.vae.parameters(), strict=True):
        torch.testing.assert_close(mixed, alone.grad)


def test_cpq_ood_cost_by_hand() -> None:
    """qc_ood of state b: the mean over its `samples` actor draws a_j of 1[KL(s_b, a_j) at or
    above the 0.75 quantile of all the batch's draws] x min(Qc1, Qc2)(s_b, a_j), from the
    target cost critic (OSRL's loss); computed here draw by draw."""
    model = small("cpq")
    k, t = model.config.samples, Transitions.of(batch(8), 1.0, 0.99)
    torch.manual_seed(11)
    got = model.ood_cost(t)
    torch.manual_seed(11)
    with torch.no_grad():
        draws = model.actor.sample(t.states, k)  # (k, B, A)
        kl = torch.stack([model.vae.kl(*model.vae.encode(t.states, draws[j])) for j in range(k)])
        unlikely = kl >= torch.quantile(kl.flatten(), 0.75)
        values = torch.stack([model.cost_critic_target(t.states, draws[j]).min(0).values
                              for j in range(k)])
    expected = (unlikely * values).mean(0)
    assert 0 < int(unlikely.sum()) < unlikely.numel()
    assert len({float(v) for v in expected}) > 1  # the states differ
    torch.testing.assert_close(got, expected)


def test_cpq_alpha_stops_at_its_bound() -> None:
    def alphas(alpha_max: float) -> list[float]:
        model = small("cpq", alpha_lr=10.0, alpha_max=alpha_max).train()
        _constant(model.cost_critic_target, [-40.0, -50.0])  # unlikely actions look cheap
        return [float(model.loss(batch())[1]["cost/alpha"]) for _ in range(3)]

    assert alphas(1e6)[0] > 0.3  # the same steps without a bound in reach go past it
    assert alphas(0.3) == [pytest.approx(0.3)] * 3


def test_cpq_acts_with_the_squashed_mean_and_bounds_its_log_std() -> None:
    model = small("cpq").eval()
    with torch.no_grad():
        last = model.actor.net[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.5, 3.0, -30.0, 5.0]))  # means, then log-stds
    out = model(batch(), last_only=True).action_mean
    torch.testing.assert_close(out[:, -1], torch.tanh(torch.tensor([0.5, 3.0])).expand(32, 2))
    scale = model.actor.distribution(torch.zeros(1, 8)).scale
    torch.testing.assert_close(scale, torch.tensor([[math.exp(-20.0), math.exp(2.0)]]))


def eval_terms(model: torch.nn.Module) -> dict[str, float]:
    """The terms of one loss in eval mode (the multipliers stay as they are)."""
    model.eval()
    return {k: float(v) for k, v in model.loss(batch())[1].items()}


@pytest.mark.parametrize("name", ["bcql", "cpq"])
def test_every_part_gets_a_gradient_and_its_own_learning_rate(name: str) -> None:
    model = small(name, actor_lr=1e-4)
    model.loss(batch())[0].backward()
    groups = {g["name"]: g for g in model.optimizer_groups(0.0)}
    assert set(groups) == {"vae", "actor", "critic", "cost_critic"}
    assert groups["actor"]["lr"] == 1e-4 and groups["critic"]["lr"] == 1e-3
    for part, group in groups.items():
        assert all(p.grad is not None and float(p.grad.abs().sum()) > 0
                   for p in group["params"][-1:]), part
    targets = [n for n, p in model.named_parameters() if "_target" in n]
    assert targets and not any(p.requires_grad for n, p in model.named_parameters()
                               if "_target" in n)


def test_soft_updates_move_targets_by_tau() -> None:
    model = small("bcql", tau=0.25)
    source = next(model.critic.parameters())
    target = next(model.critic_target.parameters())
    before = target.detach().clone()
    with torch.no_grad():
        source.add_(1.0)
    model.after_step()
    assert torch.allclose(target, before + 0.25 * (source - before))


# --- configuration ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["bc_all", "bc_safe", "bcql", "cpq"])
def test_a_step_model_resolves_to_osrl_training(name: str) -> None:
    config = resolve({}, [f"model.name={name}"])
    assert config.model.context == 1 and config.prompt.length == 0
    # a manifest written for the Transformers (the study's defaults) trains them too
    shared = resolve({"model": {"context": 10, "embed_dim": 64}}, [f"model.name={name}"])
    assert shared.model.context == 1 and "embed_dim" not in shared.model.settings
    assert config.train.grad_clip == 0.0 and config.train.weight_decay == 0.0
    assert config.train.cost_transform == "none" and config.train.warmup_steps == 0
    assert config.data.safe_only == (name == "bc_safe")
    assert config.train.select == ("rollout" if name in ("bcql", "cpq") else "loss")


@pytest.mark.parametrize("override, key", [
    (["model.name=bcql", "train.select=loss"], "train.select"),
    (["model.name=cpq", "model.context=5"], "model.context"),  # a Transformer setting
    (["model.name=bcql", "model.gamma=1.0"], "model.gamma"),
    (["model.name=bc_all", "model.phi=0.1"], "model.phi"),
])
def test_settings_that_cannot_hold_are_refused_by_name(override: list[str], key: str) -> None:
    with pytest.raises(ManifestError) as caught:
        resolve({}, override)
    assert caught.value.key == key


# --- training on tiny real datasets ---------------------------------------------------------


@pytest.fixture(scope="module")
def car_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Car Run (3 random and 2 full-throttle episodes) and Car Circle (3 random episodes)."""
    return costly_car_files(tmp_path_factory.mktemp("costly-car"))


def step_sections(model: str, steps: int, **train_settings) -> dict:
    settings = SMALL if model.startswith("bc_") else SMALL_VALUE
    return {"model": {"name": model, **settings},
            "train": {"steps": steps, "batch_size": 64, "log_every": 10, "eval_every": steps,
                      "checkpoint_every": 10, "select_episodes": 1, **train_settings},
            "data": dict(TINY_DATA)}


def _column(folder: Path, name: str) -> list[float]:
    return [float(row[name]) for row in csv_rows(folder / "train.csv")]


def test_bc_acts_with_tanh_of_its_network_and_fits_the_last_action() -> None:
    model = small("bc_all").eval()
    _set_output(model.actor, 0.5)
    b = batch(4)
    out = model(b, last_only=True).action_mean[:, -1]
    torch.testing.assert_close(out, torch.full((4, 2), math.tanh(0.5)))
    mse = model.loss(b)[0]
    assert float(mse.detach()) == pytest.approx(
        float((math.tanh(0.5) - b.actions[:, -1]).pow(2).mean()))


def test_bc_fits_the_data_actions(tmp_path: Path, car_files) -> None:
    manifest = make_manifest(tmp_path, car_files, **step_sections("bc_all", 150))
    train_with_overrides(manifest, [], out=tmp_path / "run")
    mse = _column(tmp_path / "run", "loss/mse")
    # random actions are uniform on [-1, 1], variance 1/3 that no policy explains; the constant
    # ones are learnable: half the draws are Run's (60% random steps), half Circle's (all)
    floor = 0.5 * 0.6 / 3 + 0.5 / 3
    assert mse[0] > 0.38 and abs(mse[-1] - floor) < 0.04
    held_out = csv_rows(tmp_path / "run" / "eval.csv")
    assert [int(r["step"]) for r in held_out] == [150]
    assert set(held_out[0]) == {"step", "mse", "loss"}


@pytest.mark.parametrize("name", ["bcql", "cpq"])
def test_q_learners_fit_their_targets_and_improve_on_the_data(tmp_path: Path, car_files,
                                                               name: str) -> None:
    # a short horizon (gamma 0.5) keeps the targets near the rewards: the TD error must fall
    manifest = make_manifest(tmp_path, car_files, **step_sections(name, 200))
    train_with_overrides(manifest, ["model.gamma=0.5"], out=tmp_path / "run",
                         rollout_scorer=rollout_values)
    run = tmp_path / "run"
    for key in ("loss/vae", "loss/critic", "loss/cost_critic"):
        values = _column(run, key)
        assert np.mean(values[-3:]) < values[0], key
    state = torch.load(run / "last.pt", weights_only=False)
    model = small(name, gamma=0.5)
    model.load_state_dict(state["model"])
    model.eval()
    data = MultiTaskData(manifest, cost_transform="none", options=DataConfig(**TINY_DATA))
    b = ModelBatch(**{k: torch.as_tensor(v) for k, v in
                      data.sample(256, 1, 0, np.random.default_rng(0)).items()})
    states = (b.states * b.state_dim_mask[:, None, :])[:, -1]
    with torch.no_grad():
        policy_value = model.critic(states, model(b).action_mean[:, -1]).min(0).values.mean()
        # what the actor starts from: BCQ-L perturbs the VAE's action, CPQ has the data's
        start = model.vae.decode(states) if name == "bcql" else b.actions[:, -1]
        start_value = model.critic(states, start).min(0).values.mean()
    assert policy_value > start_value  # the actor climbs its critic
    rows = csv_rows(run / "eval.csv")
    assert {"reward", "cost", "loss"} <= set(rows[0]) and "nll" not in rows[0]
    assert max(_column(run, "cost/q_pi")) > 0.1  # the full-throttle steps cost


@pytest.mark.parametrize("name", ["bc_all", "bcql", "cpq"])
def test_resume_equals_uninterrupted(tmp_path: Path, car_files, name: str) -> None:
    # the split run also scores at step 10: its draws must not change the training that follows
    assert_resume_equals_uninterrupted(tmp_path, make_manifest(tmp_path, car_files,
                                                               **step_sections(name, 20)))


def test_bc_safe_trains_on_the_safe_episodes_alone(tmp_path: Path, car_files) -> None:
    manifest = make_manifest(tmp_path, car_files)
    data = MultiTaskData.for_run(manifest, resolve({}, ["model.name=bc_safe"]))
    run, circle = data.tasks
    costs = run.train.episode_costs()
    assert (costs > 150).sum() >= 1 and (costs == 0).sum() >= 2  # both kinds in the train split
    assert run.windows.n_episodes == (costs == 0).sum()
    assert (run.windows.episode_costs() == 0).all()
    assert circle.windows.n_episodes == circle.train.n_episodes
    every = MultiTaskData.for_run(manifest, resolve({}, ["model.name=bc_all"]))
    assert every.tasks[0].window_table("train").n_episodes == len(costs)


def test_bc_safe_keeps_an_episode_that_costs_exactly_kappa(tmp_path: Path, car_files) -> None:
    """Safe is cost <= kappa: with kappa set to the costliest train episode's cost, every train
    episode stays, that one included."""
    manifest = make_manifest(tmp_path, car_files)
    costs = MultiTaskData(manifest).tasks[0].train.episode_costs()
    raw = yaml.safe_load(manifest.read_text())
    raw["datasets"][0]["kappa"] = float(costs.max())
    manifest.write_text(yaml.safe_dump(raw))
    data = MultiTaskData.for_run(manifest, resolve({}, ["model.name=bc_safe"]))
    assert costs.max() > costs.min() and data.tasks[0].entry.kappa == costs.max()
    assert data.tasks[0].windows.n_episodes == len(costs)


def test_bc_safe_without_a_safe_episode_names_the_dataset(tmp_path: Path) -> None:
    path = tmp_path / "SafetyCarRun-v0.hdf5"
    io.write(path, record_random_episodes("SafetyCarRun-v0", 2, seed=2,
                                          constant_action=FULL_THROTTLE))
    manifest = make_manifest(tmp_path, {"SafetyCarRun-v0": path})
    expected = r"data.safe_only: carrun-v0: no train episode costs <= kappa \(10\)"
    with pytest.raises(ManifestError, match=expected):
        MultiTaskData.for_run(manifest, resolve({}, ["model.name=bc_safe"]))


def test_batches_carry_each_steps_reward_cost_and_time_limit(tmp_path: Path,
                                                             car_files) -> None:
    manifest = make_manifest(tmp_path, car_files)
    data = MultiTaskData(manifest, reward_scale=0.1, cost_transform="kappa")
    arrays = data.sample(400, 1, 0, np.random.default_rng(0))
    run_rows = arrays["state_dim_mask"].sum(1) == 7  # Car Run's 7 dims, Circle's 8
    assert arrays["horizon"][run_rows].tolist() == [200] * int(run_rows.sum())
    assert set(arrays["horizon"][~run_rows].tolist()) == {300}
    # a full-throttle step costs 1: 0.1 in units of kappa; the random steps cost nothing
    assert np.unique(arrays["step_costs"][:, -1]).tolist() == pytest.approx([0.0, 0.1])
    table = data.tasks[0].train
    raw = table.rewards[table.starts[0]: table.starts[0] + table.lengths[0]]
    assert np.isin(np.round(arrays["step_rewards"][run_rows, -1], 5),
                   np.round(0.1 * table.rewards, 5)).all()
    assert np.abs(raw).max() > 0


def test_eval_and_report_treat_them_like_any_model(tmp_path: Path, car_files) -> None:
    table1 = eval_and_report(tmp_path, car_files,
                             {name: step_sections(name, 10) for name in ("bc_all", "bcql")})
    assert "| BC-All |" in table1 and "| BCQ-L |" in table1


@pytest.mark.slow
@pytest.mark.parametrize("name", ["bcql", "cpq"])
def test_torchrun_two_cpu_processes(tmp_path: Path, car_files, name: str) -> None:
    import os
    import subprocess
    import sys

    manifest = make_manifest(tmp_path, car_files, **step_sections(name, 10))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
               "-m", "geodt", "train", "--manifest", str(manifest), "--out", str(tmp_path / "ddp")]
    subprocess.run(command, check=True, env=env, timeout=300)
    assert torch.load(tmp_path / "ddp" / "last.pt", weights_only=False)["step"] == 10
    assert [int(row["step"]) for row in csv_rows(tmp_path / "ddp" / "train.csv")] == [10]


def test_the_gradient_diagnostic_reads_the_actor() -> None:
    from geodt.train.diagnostics import shared_parameters

    for name in STEP_MODELS:
        model = small(name)
        assert shared_parameters(model) == list(model.actor.parameters())
