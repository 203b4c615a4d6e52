"""GeoDT, CDT and Prompt-DT: shapes, masking, causality, ablation switches, losses, training."""

from __future__ import annotations

import math
import re

import pytest
import torch

from geodt.train.models import (
    CDTConfig,
    GeoDTConfig,
    ModelBatch,
    PromptDTConfig,
    build_model,
    config_class,
    count_parameters,
    parameter_groups,
    random_batch,
    transformer,
)
from geodt.train.models.batch import PROMPT_FIELDS
from geodt.train.models.common import apply_init, masked_mean
from geodt.train.models.context import (
    PrototypeMemory,
    RelationalStructure,
    feasibility_weights,
    prototype_balancing_loss,
    prototype_usage_stats,
)
from geodt.train.models.decomposition import (
    GeometryPredictor,
    GeometrySemanticGate,
    geometry_consistency_loss,
    geometry_target,
)
from geodt.train.models.policy import GaussianPolicyHead, policy_loss
from geodt.train.models.transformer import FastDropout, keep_mask

D_STATE, D_ACT, B, H, K = 6, 2, 3, 5, 4
# PyTorch's layer init (the default), named so that a change of default leaves these tests as they
# are: at OSRL's N(0, 0.02) start with zero biases a tiny model's gates and outputs are nearly
# constant (GeoDT's feasibility weights all 1 / m), so tests of what a part is wired to would pass
# or fail on the start's scale; the default init has its own tests below.
TINY = dict(state_dim=D_STATE, act_dim=D_ACT, embed_dim=16, n_layers=2, n_heads=2,
            max_timestep=100, dropout=0.0, init="pytorch")

GEODT_VARIANTS = {
    "full": {},
    "no_decomposition": {"decomposition": False},
    "no_prototypes": {"prototypes": 0},
    "no_feasibility": {"feasibility_weighting": False},
    "no_geo": {"lambda_geo": 0.0},
    "balance": {"lambda_bal": 0.1},
    "additive": {"weighting": "additive"},
}
ALL_MODELS = [("geodt", v) for v in GEODT_VARIANTS.values()] + [
    ("cdt", {}), ("pdt", {}), ("pdt", {"use_cost": True})]
ALL_IDS = [f"geodt-{k}" for k in GEODT_VARIANTS] + ["cdt", "pdt", "pdt-cost"]


def tiny(name: str, **overrides: object) -> torch.nn.Module:
    torch.manual_seed(0)
    config = {**TINY, **overrides}
    return build_model(name, config_class(name)(**config))


def make_batch(seed: int = 0, pad: bool = True) -> ModelBatch:
    """Sample 0 is padded (2 left steps, 2 right prompt steps, 2 state dims); sample 1 is not."""
    g = torch.Generator().manual_seed(seed)
    batch = random_batch(B, H, K, D_STATE, D_ACT, generator=g)
    if not pad:
        return batch
    mask, prompt_mask, dim_mask = batch.mask.clone(), batch.prompt_mask.clone(), \
        batch.state_dim_mask.clone()
    mask[0, :2] = False
    prompt_mask[0, -2:] = False
    dim_mask[0, -2:] = False
    dim_mask[2, -1] = False
    return batch.replace(mask=mask, next_valid=mask.clone(), prompt_mask=prompt_mask,
                         state_dim_mask=dim_mask)


def perturb_padding(batch: ModelBatch, seed: int = 1) -> ModelBatch:
    """New random values wherever a mask says "padding" (steps, prompt steps, state dims)."""
    g = torch.Generator().manual_seed(seed)

    def noise(x: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
        where = where.expand_as(x)
        if x.dtype == torch.long:
            return torch.where(where, torch.randint(0, 90, x.shape, generator=g), x)
        return torch.where(where, torch.randn(x.shape, generator=g) * 5, x)

    pad_step = ~batch.mask
    pad_prompt = ~batch.prompt_mask
    pad_dim = ~batch.state_dim_mask[:, None, :]
    changes = {}
    for name in ("states", "next_states"):
        changes[name] = noise(noise(getattr(batch, name), pad_step[..., None]), pad_dim)
    for name in ("actions",):
        changes[name] = noise(getattr(batch, name), pad_step[..., None])
    for name in ("returns_to_go", "costs_to_go", "step_costs", "timesteps"):
        changes[name] = noise(getattr(batch, name), pad_step)
    changes["prompt_states"] = noise(noise(batch.prompt_states, pad_prompt[..., None]), pad_dim)
    changes["prompt_actions"] = noise(batch.prompt_actions, pad_prompt[..., None])
    for name in ("prompt_returns_to_go", "prompt_costs_to_go", "prompt_timesteps"):
        changes[name] = noise(getattr(batch, name), pad_prompt)
    return batch.replace(**changes)


def names(model: torch.nn.Module) -> set[str]:
    return {n for n, _ in model.named_parameters()}


# ---------------------------------------------------------------- shapes and the registry


@pytest.mark.parametrize(("name", "overrides"), ALL_MODELS, ids=ALL_IDS)
def test_output_shapes(name: str, overrides: dict) -> None:
    model = tiny(name, **overrides).eval()
    out = model(make_batch())
    assert out.action_mean.shape == (B, H, D_ACT)
    assert out.action_log_std.shape == (B, H, D_ACT)
    assert torch.isfinite(out.action_mean).all() and torch.isfinite(out.action_log_std).all()
    total, terms = model.loss(make_batch())
    assert total.dim() == 0 and torch.isfinite(total)
    assert all(v.dim() == 0 and not v.requires_grad for v in terms.values())
    assert float(terms["loss/total"]) == pytest.approx(float(total.detach()))
    if name == "cdt":
        assert out.cost_logits.shape == (B, H)
        no_prompt = make_batch().replace(**{f: None for f in PROMPT_FIELDS})
        assert torch.equal(model(no_prompt).action_mean, out.action_mean)


@pytest.mark.parametrize(("name", "overrides"), ALL_MODELS, ids=ALL_IDS)
def test_last_only_equals_the_full_forward_at_the_last_step(name: str, overrides: dict) -> None:
    model = tiny(name, **overrides).eval()
    batch = make_batch()
    full, last = model(batch), model(batch, last_only=True)
    assert last.action_mean.shape == last.action_log_std.shape == (B, 1, D_ACT)
    torch.testing.assert_close(last.action_mean[:, 0], full.action_mean[:, -1])
    torch.testing.assert_close(last.action_log_std[:, 0], full.action_log_std[:, -1])


def test_geodt_output_fields() -> None:
    model = tiny("geodt").eval()
    out = model(make_batch())
    assert out.gate.shape == (B, H, D_STATE) and out.s_geo.shape == (B, H, D_STATE)
    assert out.c_geo.shape == (B, 16)
    assert out.beta.shape == (B, 8)
    assert torch.allclose(out.beta.sum(-1), torch.ones(B))
    assert out.feasibility.shape == (B, K) and out.prompt_attention.shape == (B, K, K)
    # The gate is 0 on padded dims; with Ĉ >= 0 the feasibility weight never exceeds 0.5.
    assert (out.gate[0, :, -2:] == 0).all() and (out.gate[1] > 0).all()
    assert float(out.feasibility.max()) <= 0.5


def test_build_model_registry() -> None:
    model = build_model("GeoDT", {"state_dim": 39, "act_dim": 2})
    assert type(model).__name__ == "GeoDT"
    assert model.config.embed_dim == 128 and model.config.prototypes == 8
    with pytest.raises(ValueError, match="unknown model"):
        build_model("bc", {"state_dim": 3, "act_dim": 1})
    with pytest.raises(TypeError, match="CDTConfig"):
        build_model("cdt", GeoDTConfig(state_dim=3, act_dim=1))
    with pytest.raises(TypeError):
        build_model("cdt", {"state_dim": 3, "act_dim": 1, "prompt": 20})


def test_config_defaults_and_checks() -> None:
    assert CDTConfig(3, 1).context == 10 and CDTConfig(3, 1).cost_loss_weight == 0.02
    assert PromptDTConfig(3, 1).n_heads == 1 and not PromptDTConfig(3, 1).use_cost
    geo = GeoDTConfig(3, 1)
    assert (geo.context, geo.prompt, geo.n_heads, geo.n_layers) == (20, 20, 8, 3)
    for bad in ({"prototypes": 1}, {"prototypes": 0, "lambda_bal": 0.1}, {"n_heads": 3},
                {"weighting": "both"}, {"lambda_geo": -1.0}, {"cost_transform": "50-x"},
                {"alpha": float("nan")}, {"lambda_bal": float("nan")},
                {"init_temperature": float("nan")}, {"n_layers": True}, {"context": 1.0}):
        with pytest.raises(ValueError):
            GeoDTConfig(3, 1, **bad)


def test_batch_validate_names_the_field() -> None:
    batch = make_batch()
    batch.validate(D_STATE, D_ACT, max_timestep=100)
    with pytest.raises(ValueError, match="actions"):
        batch.replace(actions=batch.actions[..., :1]).validate(D_STATE, D_ACT)
    with pytest.raises(ValueError, match="max_timestep"):
        batch.validate(D_STATE, D_ACT, max_timestep=10)
    with pytest.raises(ValueError, match="prompt"):
        tiny("geodt")(batch.replace(prompt_states=None))


def test_batch_validate_the_timestep_bound_is_exclusive() -> None:
    batch = make_batch()
    top = max(int(batch.timesteps[batch.mask].max()),
              int(batch.prompt_timesteps[batch.prompt_mask].max()))
    batch.validate(D_STATE, D_ACT, max_timestep=top + 1)  # an embedding of top + 1 rows holds it
    with pytest.raises(ValueError, match=rf"timesteps: real steps span \[\d+, {top}\], outside "
                                         rf"\[0, {top}\)"):
        batch.validate(D_STATE, D_ACT, max_timestep=top)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("cost_scale", torch.tensor([2.0, 0.0, 2.0]), "cost_scale: every kappa must be > 0"),
    ("horizon", torch.tensor([200, 0, 200]), "horizon: every time limit must be >= 1"),
    ("next_valid", None, "next_valid: dtype torch.float32, expected torch.bool"),
    ("horizon", None, "horizon: dtype torch.int32, expected torch.long"),
    ("prompt_timesteps", None, "prompt_timesteps: dtype torch.float32, expected torch.long"),
    ("state_dim_mask", None, "state_dim_mask: dtype torch.float32, expected torch.bool"),
])
def test_batch_validate_refuses_each_bad_value_or_dtype(field: str, value: torch.Tensor | None,
                                                       message: str) -> None:
    batch = make_batch()
    assert batch.batch_size == 3
    if value is None:  # the field's own values in the wrong dtype
        wrong = {"horizon": torch.int32}.get(field, torch.float32)
        value = getattr(batch, field).to(wrong)
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        batch.replace(**{field: value}).validate(D_STATE, D_ACT)


def test_require_prompt_gives_the_prompt_fields_or_names_the_missing() -> None:
    batch = make_batch()
    prompt = batch.require_prompt("GeoDT")
    for name in PROMPT_FIELDS:
        assert getattr(prompt, name.removeprefix("prompt_")) is getattr(batch, name)
    with pytest.raises(ValueError, match="^PromptDT needs a prompt, but the batch has no "
                                         "prompt_actions, prompt_mask$"):
        batch.replace(prompt_actions=None, prompt_mask=None).require_prompt("PromptDT")
    moved = batch.replace(prompt_mask=None).to("cpu")
    assert moved.prompt_mask is None and torch.equal(moved.states, batch.states)


# ---------------------------------------------------------------- masking and causality


@pytest.mark.parametrize(("name", "overrides"), ALL_MODELS, ids=ALL_IDS)
def test_padding_invariance(name: str, overrides: dict) -> None:
    model = tiny(name, **overrides).eval()
    batch = make_batch()
    other = perturb_padding(batch)
    assert not torch.equal(batch.states, other.states)
    with torch.no_grad():
        a, b = model(batch), model(other)
        real = batch.mask
        assert torch.allclose(a.action_mean[real], b.action_mean[real], atol=1e-5)
        assert torch.allclose(a.action_log_std[real], b.action_log_std[real], atol=1e-5)
        # The losses only read real steps, real prompt steps and real dims.
        assert float(model.loss(batch)[0]) == pytest.approx(float(model.loss(other)[0]),
                                                            abs=1e-5)


@pytest.mark.parametrize(("name", "overrides"), ALL_MODELS, ids=ALL_IDS)
def test_causality(name: str, overrides: dict) -> None:
    model = tiny(name, **overrides).eval()
    batch = make_batch(pad=False)
    t = 2
    g = torch.Generator().manual_seed(5)
    future = torch.zeros(B, H, dtype=torch.bool)
    future[:, t + 1:] = True

    def change(x: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
        return torch.where(where.expand_as(x), torch.randn(x.shape, generator=g) * 3, x)

    f3 = future[..., None]
    act_where = f3.clone()
    act_where[:, t] = True  # a_t itself must not inform the prediction of a_t
    other = batch.replace(
        states=change(batch.states, f3), next_states=change(batch.next_states, f3),
        actions=change(batch.actions, act_where),
        returns_to_go=change(batch.returns_to_go, future),
        costs_to_go=change(batch.costs_to_go, future),
        timesteps=torch.where(future, batch.timesteps + 7, batch.timesteps))
    with torch.no_grad():
        a, b = model(batch), model(other)
    assert torch.allclose(a.action_mean[:, : t + 1], b.action_mean[:, : t + 1], atol=1e-5)
    assert torch.allclose(a.action_log_std[:, : t + 1], b.action_log_std[:, : t + 1], atol=1e-5)
    assert not torch.allclose(a.action_mean[:, t + 1], b.action_mean[:, t + 1], atol=1e-4)


# ---------------------------------------------------------------- ablation switches


@pytest.mark.parametrize(("overrides", "removed"), [
    ({"decomposition": False}, "gate."),
    ({"prototypes": 0}, "context.prototypes."),
    ({"lambda_geo": 0.0}, "predictor."),
])
def test_ablation_removes_exactly_its_parameters(overrides: dict, removed: str) -> None:
    full = names(tiny("geodt"))
    ablated = names(tiny("geodt", **overrides))
    assert ablated < full
    assert full - ablated == {n for n in full if n.startswith(removed)}
    assert len(full - ablated) >= 2


@pytest.mark.parametrize("overrides", [{"feasibility_weighting": False}, {"lambda_bal": 0.5},
                                       {"weighting": "additive"}])
def test_switches_without_parameters(overrides: dict) -> None:
    full, other = tiny("geodt"), tiny("geodt", **overrides)
    assert {n: p.shape for n, p in full.named_parameters()} == \
        {n: p.shape for n, p in other.named_parameters()}


def test_baseline_switches() -> None:
    assert names(tiny("pdt", use_cost=True)) - names(tiny("pdt")) == {
        "embed_cost.weight", "embed_cost.bias",
        "prompt_embed_cost.weight", "prompt_embed_cost.bias"}
    assert names(tiny("cdt")) - names(tiny("cdt", cost_loss_weight=0.0)) == {
        "cost_head.weight", "cost_head.bias"}
    assert not any(n.startswith("prompt") for n in names(tiny("cdt")))


def test_feasibility_weighting_changes_outputs_not_parameters() -> None:
    full = tiny("geodt").eval()
    with torch.no_grad():  # sharpen the relational logits: at init they are ~0, and scaling
        full.context.relation.query.weight.mul_(10.0)  # ~0 logits by w_i w_j changes ~nothing
        full.context.relation.key.weight.mul_(10.0)
    plain = tiny("geodt", feasibility_weighting=False).eval()
    plain.load_state_dict(full.state_dict())
    additive = tiny("geodt", weighting="additive").eval()
    additive.load_state_dict(full.state_dict())
    batch = make_batch()
    costlier = batch.replace(prompt_costs_to_go=(batch.prompt_costs_to_go * 4 + 3)
                             * batch.prompt_mask)
    with torch.no_grad():
        # Prompt costs reach GeoDT only through the weights of eq. 10 (at initialization c_geo
        # has little influence on the action, so c_geo is compared, and the action exactly).
        a, b = full(batch), full(costlier)
        assert float((a.c_geo - b.c_geo).abs().max()) > 1e-5
        assert not torch.equal(a.action_mean, b.action_mean)
        a, b = plain(batch), plain(costlier)
        assert torch.equal(a.c_geo, b.c_geo) and torch.equal(a.action_mean, b.action_mean)
        assert float((full(batch).c_geo - plain(batch).c_geo).abs().max()) > 1e-5
        assert float((full(batch).c_geo - additive(batch).c_geo).abs().max()) > 1e-5
        assert plain(batch).feasibility is None


def test_feasibility_weights_scale_and_saturation() -> None:
    kappa = torch.tensor([10.0, 10.0])
    w = feasibility_weights(torch.tensor([[0.0, 10.0, 200.0], [0.0, 0.0, 0.0]]), kappa, 1.0)
    assert w[0, 0] == pytest.approx(0.5) and w[0, 1] == pytest.approx(1 / (1 + math.e))
    assert float(w[0, 2]) < 1e-8  # 20 budgets of remaining cost: saturated at ~0
    sharp = feasibility_weights(torch.tensor([[10.0]]), kappa[:1], 2.0)
    assert float(sharp) == pytest.approx(1 / (1 + math.e ** 2))  # sigmoid(-alpha C / kappa)
    log_w = feasibility_weights(torch.tensor([[1e4]]), kappa[:1], 1.0, log=True)
    assert torch.isfinite(log_w).all() and float(log_w) == pytest.approx(-1e3)


def _identity_relation(weighting: str) -> RelationalStructure:
    """Eq. 8-10 with W_q = W_k = W_v = I on D = 2, so every logit is z_i . z_j / sqrt(2)."""
    relation = RelationalStructure(2, alpha=1.0, weighting=weighting)
    with torch.no_grad():
        for layer in (relation.query, relation.key, relation.value):
            layer.weight.copy_(torch.eye(2, dtype=torch.float64))
    return relation.double()


def test_feasibility_weighting_of_the_relational_logits_by_hand() -> None:
    """Three real prompt steps and one padded; the weights w_i differ from step to step."""
    z = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [5.0, 5.0]]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True, False]])
    costs = torch.tensor([[0.0, 2.0, 6.0, 0.0]], dtype=torch.float64)
    kappa = torch.tensor([2.0], dtype=torch.float64)
    w = torch.sigmoid(-costs[0, :3] / 2.0)  # sigmoid(0), sigmoid(-1), sigmoid(-3)
    real = z[0, :3]
    logits = real @ real.T / math.sqrt(2.0)
    expected = {
        "multiplicative": torch.softmax(logits * w[:, None] * w[None, :], dim=-1),  # eq. 10
        "additive": torch.softmax(logits + torch.log(w)[None, :], dim=-1),
    }
    for weighting, attention in expected.items():
        with torch.no_grad():
            out = _identity_relation(weighting)(z, mask, costs, kappa)
        torch.testing.assert_close(out.weights[0, :3], w, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(out.attention[0, :3, :3], attention, rtol=1e-12, atol=1e-12)
        assert float(out.attention[0, :, 3].abs().max()) == 0.0  # the padded key
        # h_i = sum_j A_ij z_j, pooled over the real steps only
        torch.testing.assert_close(out.summary[0], (attention @ real).mean(0), rtol=1e-12,
                                   atol=1e-12)


def test_prototype_memory_retrieval_by_hand() -> None:
    """Eq. 12 with phi_q = I: beta = softmax_m(h . p_m / sqrt(D)), h_proto = sum_m beta_m p_m."""
    memory = PrototypeMemory(3, 2).double()
    prototypes = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]], dtype=torch.float64)
    with torch.no_grad():
        memory.prototypes.copy_(prototypes)
        memory.query.weight.copy_(torch.eye(2, dtype=torch.float64))
        memory.query.bias.zero_()
    summary = torch.tensor([[2.0, 0.0], [0.0, -1.0]], dtype=torch.float64)
    with torch.no_grad():
        h_proto, beta = memory(summary)
    # Row 0: logits (2, 0, -2) / sqrt(2); row 1: (0, -1, 1) / sqrt(2).
    logits = torch.tensor([[2.0, 0.0, -2.0], [0.0, -1.0, 1.0]], dtype=torch.float64)
    expected = torch.exp(logits / math.sqrt(2.0))
    expected = expected / expected.sum(-1, keepdim=True)
    torch.testing.assert_close(beta, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(beta.sum(-1), torch.ones(2, dtype=torch.float64))
    torch.testing.assert_close(h_proto, expected @ prototypes, rtol=1e-12, atol=1e-12)


def test_geodt_total_loss_weighs_l_geo_by_lambda_geo() -> None:
    """Eq. 19: total = L_pol (+ its temperature loss) + lambda_geo x L_geo, at lambda_geo != 1."""
    batch = make_batch()
    model = tiny("geodt", lambda_geo=0.25).eval()
    total, terms = model.loss(batch)
    assert float(terms["loss/geo"]) > 0.1  # a term big enough for its weight to show
    expected = terms["loss/policy"] + terms["loss/temperature"] + 0.25 * terms["loss/geo"]
    torch.testing.assert_close(total.detach(), expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("name", "overrides"), ALL_MODELS, ids=ALL_IDS)
def test_every_parameter_gets_a_gradient(name: str, overrides: dict) -> None:
    model = tiny(name, dropout=0.1, **overrides).train()
    total, _ = model.loss(make_batch())
    total.backward()
    missing = [n for n, p in model.named_parameters()
               if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert missing == []


def test_parameter_groups_cover_every_parameter_once() -> None:
    model = tiny("geodt")
    groups = {g["name"]: g for g in parameter_groups(model, weight_decay=1e-4)}
    ids = [id(p) for g in groups.values() for p in g["params"]]
    assert sorted(ids) == sorted(id(p) for p in model.parameters())
    assert groups["temperature"]["params"] == [model.policy.log_alpha]
    assert groups["decay"]["weight_decay"] == 1e-4 and groups["no_decay"]["weight_decay"] == 0
    assert groups["temperature"]["weight_decay"] == 0
    no_decay = {id(p) for p in groups["no_decay"]["params"]}
    assert id(model.context.prototypes.prototypes) in no_decay
    assert id(model.transformer.timestep_embedding.weight) in no_decay


def test_parameter_groups_never_decay_a_vector_whatever_its_name() -> None:
    """A 1-d parameter (a learned scale, say) is not a weight matrix: no decay, even when its
    name is not one of the names kept out of decay."""
    model = torch.nn.Module()
    model.scale = torch.nn.Parameter(torch.ones(3))
    model.proj = torch.nn.Linear(3, 3)
    groups = {g["name"]: g["params"] for g in parameter_groups(model, weight_decay=0.1)}
    assert groups["decay"] == [model.proj.weight]
    assert groups["no_decay"] == [model.scale, model.proj.bias]


# ---------------------------------------------------------------- losses


def _closed_gate(d: int, value: float) -> GeometrySemanticGate:
    """A gate whose output is the constant `value` on every dim."""
    gate = GeometrySemanticGate(d, hidden_dim=8)
    with torch.no_grad():
        gate.mlp[-1].weight.zero_()
        gate.mlp[-1].bias.fill_(math.log(value / (1 - value)))
    return gate


def test_gate_splits_each_state_into_m_s_and_one_minus_m_s() -> None:
    """Eq. 3-4 by hand: m = sigmoid(MLP(s)) with padded dims zeroed before the MLP and m = 0
    there; s_geo = m s and s_sem = (1 - m) s. Garbage in a padded dim changes nothing, also when
    `gate` is called on its own."""
    torch.manual_seed(0)
    gate = GeometrySemanticGate(4, hidden_dim=8)
    states = torch.randn(2, 3, 4)
    dims = torch.tensor([[True, True, True, False], [True] * 4])
    zeroed = states * dims[:, None, :]
    expected_m = torch.sigmoid(gate.mlp(zeroed)) * dims[:, None, :]
    garbage = states.clone()
    garbage[0, :, 3] = 50.0
    with torch.no_grad():
        out = gate(garbage, dims)
        torch.testing.assert_close(gate.gate(garbage, dims), expected_m)
    torch.testing.assert_close(out.gate, expected_m)
    torch.testing.assert_close(out.s_geo, expected_m * zeroed)
    torch.testing.assert_close(out.s_sem, (1 - expected_m) * zeroed)
    assert not torch.allclose(out.s_geo, out.s_sem)  # m is not 0.5 everywhere


def test_gate_starts_at_an_even_split() -> None:
    """The gate MLP's output bias starts at 0 (so m starts near 0.5) under either init."""
    for init in ("pytorch", "osrl"):
        model = tiny("geodt", init=init)
        assert float(model.gate.mlp[-1].bias.detach().abs().max()) == 0.0, init
    gate = GeometrySemanticGate(6, hidden_dim=8)
    assert float(gate.mlp[-1].bias.detach().abs().max()) == 0.0


def test_geometry_loss_takes_no_gradient_through_its_target() -> None:
    """The target is detached inside the loss whatever the caller passed (the stop-gradient of
    eq. 6's target)."""
    prediction = torch.randn(2, 3, 4, requires_grad=True)
    target = torch.randn(2, 3, 4, requires_grad=True)
    loss, _ = geometry_consistency_loss(prediction, target, torch.ones(2, 3, dtype=torch.bool))
    loss.backward()
    assert target.grad is None
    assert prediction.grad is not None and float(prediction.grad.abs().sum()) > 0


def test_l_geo_trains_the_gate_through_its_prediction() -> None:
    """L_geo's gradient reaches the gate through f_psi(s_geo^t, a_t) (the target is detached):
    the gate's gradient at lambda_geo = 2 minus the one at 1 is L_geo's own, and not zero."""
    batch = make_batch()
    grads = []
    for weight in (1.0, 2.0):
        model = tiny("geodt", lambda_geo=weight).eval()
        total, _ = model.loss(batch)
        total.backward()
        grads.append(torch.cat([p.grad.flatten() for p in model.gate.parameters()]))
    assert float((grads[1] - grads[0]).abs().max()) > 1e-6


def test_the_prompt_goes_through_the_same_gate() -> None:
    """c_geo is built from the gated prompt states m(s) s (eq. 3-4 on the prompt, then 7-13)."""
    batch = make_batch()
    model = tiny("geodt").eval()
    with torch.no_grad():
        prompt = model.gate(batch.prompt_states, batch.state_dim_mask)
        expected = model.context(prompt.s_geo, batch.prompt_mask, batch.prompt_costs_to_go,
                                 batch.cost_scale).c_geo
        ungated = model.context(batch.prompt_states * batch.state_dim_mask[:, None, :],
                                batch.prompt_mask, batch.prompt_costs_to_go,
                                batch.cost_scale).c_geo
        got = model.encode_prompt(batch).c_geo
    torch.testing.assert_close(got, expected)
    assert not torch.allclose(got, ungated, atol=1e-5)


def test_gate_collapse_does_not_lower_the_normalized_loss() -> None:
    torch.manual_seed(0)
    d, a = 5, 2
    states, next_states = torch.randn(4, 6, d), torch.randn(4, 6, d)
    actions = torch.randn(4, 6, a)
    pairs = torch.ones(4, 6, dtype=torch.bool)
    # The trivial predictor (outputs zeros), which is what a collapsing gate invites.
    zero = GeometryPredictor(d, a, hidden_dim=8)
    with torch.no_grad():
        zero.net[-1].weight.zero_()
        zero.net[-1].bias.zero_()

    def losses(gate_value: float) -> tuple[float, float]:
        gate = _closed_gate(d, gate_value)
        prediction = zero(gate(states).s_geo, actions)
        target = geometry_target(gate, next_states)
        assert not target.requires_grad
        raw = geometry_consistency_loss(prediction, target, pairs, normalization="none")[0]
        norm = geometry_consistency_loss(prediction, target, pairs)[0]
        return float(raw.detach()), float(norm.detach())

    raw_open, norm_open = losses(0.5)
    raw_closed, norm_closed = losses(1e-3)
    assert raw_closed < 1e-4 * raw_open  # eq. 6 read literally: closing the gate is free
    assert norm_open == pytest.approx(1.0, abs=1e-4)  # zero prediction scores exactly 1 ...
    assert norm_closed > 0.98  # ... however far the gate is closed (down to the eps floor)
    # And for any predictor: shrinking prediction and target together changes nothing.
    prediction, target = torch.randn(4, 6, d), torch.randn(4, 6, d)
    scaled = geometry_consistency_loss(prediction * 1e-2, target * 1e-2, pairs)[0]
    assert float(scaled) == pytest.approx(
        float(geometry_consistency_loss(prediction, target, pairs)[0]), rel=1e-3)


def test_gate_collapse_inside_geodt_loss() -> None:
    batch = make_batch()
    results = {}
    for normalization in ("magnitude", "none"):
        model = tiny("geodt", geo_normalization=normalization).eval()
        with torch.no_grad():
            model.gate.mlp[-1].weight.zero_()
            model.gate.mlp[-1].bias.fill_(-7.0)  # m ~ 9e-4
            model.predictor.net[-1].weight.zero_()
            model.predictor.net[-1].bias.zero_()
        _, terms = model.loss(batch)
        assert float(terms["gate/mean"]) < 1e-3
        results[normalization] = float(terms["loss/geo"])
    assert results["none"] < 1e-6
    assert results["magnitude"] > 0.98


def test_geodt_l_geo_targets_the_gated_next_states() -> None:
    """With the gate fixed at 0.5 and f_psi outputting 0, raw eq. 6 is the mean over valid pairs
    and real dims of (0.5 s_{t+1})^2 per sample, averaged over the samples with a pair. Sample
    1's episode ends at its last step (no successor there), so a pair needs `next_valid` too."""
    batch = make_batch()
    next_valid = batch.next_valid.clone()
    next_valid[1, -1] = False
    batch = batch.replace(next_valid=next_valid)
    assert not torch.equal(batch.mask & batch.next_valid, batch.mask)
    model = tiny("geodt", geo_normalization="none").eval()
    with torch.no_grad():
        model.gate.mlp[-1].weight.zero_()
        model.gate.mlp[-1].bias.zero_()  # m = sigmoid(0) = 0.5 on every real dim
        model.predictor.net[-1].weight.zero_()
        model.predictor.net[-1].bias.zero_()
        _, terms = model.loss(batch)
    entries = (batch.mask & batch.next_valid)[..., None] & batch.state_dim_mask[:, None, :]
    squares = (0.5 * batch.next_states).pow(2) * entries
    count = entries.sum((1, 2))
    assert bool((count > 0).all())
    expected = (squares.sum((1, 2)) / count).mean()
    torch.testing.assert_close(terms["loss/geo"], expected, rtol=1e-6, atol=1e-7)
    assert float(terms["gate/mean"]) == pytest.approx(0.5)


@pytest.mark.parametrize("name,overrides",
                         [("geodt", {}), ("cdt", {}), ("pdt", {"use_cost": True})],
                         ids=["geodt", "cdt", "pdt-cost"])
def test_return_and_cost_to_go_each_enter_through_their_own_embedding(
        name: str, overrides: dict) -> None:
    """With `embed_return` zeroed the actions no longer depend on the return-to-go and still
    depend on the cost-to-go, and the other way round: the two targets are not swapped."""
    batch = make_batch()
    moved = {"returns_to_go": batch.returns_to_go + 3.0, "costs_to_go": batch.costs_to_go + 3.0}
    for zeroed, ignored in (("embed_return", "returns_to_go"), ("embed_cost", "costs_to_go")):
        model = tiny(name, **overrides).eval()
        with torch.no_grad():
            getattr(model, zeroed).weight.zero_()
            getattr(model, zeroed).bias.zero_()
            base = model(batch).action_mean
            for field, values in moved.items():
                changed = model(batch.replace(**{field: values})).action_mean
                if field == ignored:
                    torch.testing.assert_close(changed, base)
                else:
                    assert not torch.allclose(changed, base, atol=1e-5), (zeroed, field)


def test_geometry_loss_masks_pairs_and_dims() -> None:
    prediction, target = torch.zeros(2, 3, 4), torch.ones(2, 3, 4)
    pairs = torch.tensor([[True, False, False], [False, False, False]])
    dims = torch.tensor([[True, True, False, False], [True] * 4])
    target[0, 1:] = 100.0  # invalid pairs
    target[0, :, 2:] = 100.0  # padded dims
    loss, stats = geometry_consistency_loss(prediction, target, pairs, dims, "none")
    assert float(loss) == pytest.approx(1.0) and float(stats["mse"]) == pytest.approx(1.0)
    # No valid pair at all: 0, not NaN, and still part of the graph.
    prediction.requires_grad_(True)
    empty, _ = geometry_consistency_loss(prediction, target, torch.zeros(2, 3, dtype=torch.bool))
    assert float(empty.detach()) == 0.0 and empty.requires_grad


def test_prototype_balancing_loss() -> None:
    M = 8
    uniform = torch.full((5, M), 1.0 / M)
    assert float(prototype_balancing_loss(uniform)) == pytest.approx(-math.log(M))
    one_hot = torch.zeros(5, M)
    one_hot[:, 3] = 1.0
    assert float(prototype_balancing_loss(one_hot)) == pytest.approx(0.0, abs=1e-6)
    # Each sample one-hot on a different prototype: sharp retrieval but balanced usage.
    spread = torch.eye(M)
    assert float(prototype_balancing_loss(spread)) == pytest.approx(-math.log(M))
    stats = prototype_usage_stats(spread)
    assert float(stats["entropy"]) == pytest.approx(0.0, abs=1e-6)
    assert float(stats["usage_entropy"]) == pytest.approx(math.log(M))
    # Masked-out samples (no prompt) do not count in the mean usage: (1/2, 1/2), not (2/3, 1/3).
    two = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    masked = prototype_balancing_loss(two, torch.tensor([True, True, False]))
    assert float(masked) == pytest.approx(-math.log(2))


def test_balancing_term_enters_the_geodt_loss() -> None:
    batch = make_batch()
    plain, balanced = tiny("geodt").eval(), tiny("geodt", lambda_bal=0.5).eval()
    balanced.load_state_dict(plain.state_dict())
    total_plain, terms_plain = plain.loss(batch)
    total_bal, terms_bal = balanced.loss(batch)
    assert "loss/bal" not in terms_plain
    difference = float((total_bal - total_plain).detach())
    assert difference == pytest.approx(0.5 * float(terms_bal["loss/bal"]), abs=1e-5)
    assert "loss/geo" not in tiny("geodt", lambda_geo=0.0).loss(batch)[1]


def test_geodt_loss_terms_read_the_prompt_mask() -> None:
    batch = make_batch()
    prompt_mask = batch.prompt_mask.clone()
    prompt_mask[1] = False  # a sample without a prompt step
    batch = batch.replace(prompt_mask=prompt_mask)
    model = tiny("geodt", lambda_bal=0.5).eval()
    out = model(batch)
    _, terms = model.loss(batch)
    torch.testing.assert_close(terms["feasibility/w_mean"],
                               masked_mean(out.feasibility, prompt_mask))
    torch.testing.assert_close(terms["loss/bal"],
                               prototype_balancing_loss(out.beta, prompt_mask.any(1)))


def test_policy_loss_pieces() -> None:
    mean, log_std = torch.zeros(2, 3, 2), torch.zeros(2, 3, 2)
    actions = torch.zeros(2, 3, 2)
    mask = torch.ones(2, 3, dtype=torch.bool)
    mask[0, 0] = False
    actions[0, 0] = 100.0  # a padded step: ignored
    log_alpha = torch.tensor(math.log(0.1), requires_grad=True)
    out = policy_loss(mean, log_std, actions, mask, log_alpha, target_entropy=-2.0)
    joint_entropy = 2 * 0.5 * (1 + math.log(2 * math.pi))
    assert float(out.nll) == pytest.approx(math.log(2 * math.pi))  # 2 dims x 0.5 log 2pi
    assert float(out.entropy) == pytest.approx(joint_entropy)
    assert float(out.policy) == pytest.approx(float(out.nll) - 0.1 * joint_entropy)
    out.total.backward()
    # d/d log_alpha of alpha * (H - target): the temperature falls when H is above target.
    assert float(log_alpha.grad) == pytest.approx(0.1 * (joint_entropy + 2.0))


def test_gaussian_log_prob_and_a_masked_action_dim_by_hand() -> None:
    """log N(a; mu, sigma^2) per dim at sigma = 2: -z^2 / 2 - log sigma - log(2 pi) / 2 with
    z = (a - mu) / sigma; a masked action dim counts in neither the nll nor the entropy."""
    mean = torch.tensor([[[0.5, 0.0]]])
    log_std = torch.full((1, 1, 2), math.log(2.0))
    actions = torch.tensor([[[1.5, 100.0]]])
    per_dim = -0.5 * 0.5**2 - math.log(2.0) - 0.5 * math.log(2 * math.pi)
    mask = torch.ones(1, 1, dtype=torch.bool)
    out = policy_loss(mean, log_std, actions, mask, torch.tensor(0.0), target_entropy=-1.0,
                      action_dim_mask=torch.tensor([[True, False]]))
    assert float(out.nll) == pytest.approx(-per_dim)
    assert float(out.entropy) == pytest.approx(math.log(2.0) + 0.5 * (1 + math.log(2 * math.pi)))


def test_cdt_cost_classifier_by_hand() -> None:
    """CDT's auxiliary loss: BCE of the cost logit against step cost > 0 over the real steps,
    weighted by cost_loss_weight in the total; its accuracy counts logit > 0 as "costly". With
    the head's output fixed at +10, the loss and accuracy are known in closed form."""
    batch = make_batch()
    costs = torch.zeros_like(batch.step_costs)
    costs[:, ::3] = 1.0
    costs[1, 1] = 2.5  # any positive cost is a costly step
    batch = batch.replace(step_costs=costs)
    model = tiny("cdt", cost_loss_weight=0.5).eval()
    with torch.no_grad():
        model.cost_head.weight.zero_()
        model.cost_head.bias.fill_(10.0)
        total, terms = model.loss(batch)
    costly = (costs > 0) & batch.mask
    share = float(costly.sum() / batch.mask.sum())
    assert 0 < share < 0.5
    soft = math.log1p(math.exp(-10.0))
    expected = share * soft + (1 - share) * (10.0 + soft)
    assert float(terms["loss/cost"]) == pytest.approx(expected, rel=1e-5)
    assert float(terms["cost/accuracy"]) == pytest.approx(share)
    torch.testing.assert_close(
        total, terms["loss/policy"] + terms["loss/temperature"] + 0.5 * terms["loss/cost"])


def test_cdt_cost_logit_reads_the_action_token() -> None:
    """The cost of step t is predicted from the token of a_t (after it in the sequence), so it
    changes with that step's action."""
    batch = make_batch(pad=False)
    model = tiny("cdt").eval()
    actions = batch.actions.clone()
    actions[:, -1] += 1.0
    with torch.no_grad():
        before = model(batch).cost_logits
        after = model(batch.replace(actions=actions)).cost_logits
    assert not torch.allclose(before[:, -1], after[:, -1], atol=1e-5)
    torch.testing.assert_close(before[:, :-1], after[:, :-1])


def test_the_temperature_loss_trains_the_temperature_alone() -> None:
    """alpha * (H - target) moves log_alpha only; the entropy's own pull on the policy is the
    policy term's -alpha H. The head's default target entropy is -act_dim."""
    log_std = torch.full((2, 3, 2), -0.5, requires_grad=True)
    log_alpha = torch.tensor(math.log(0.1), requires_grad=True)
    mask = torch.ones(2, 3, dtype=torch.bool)
    out = policy_loss(torch.zeros(2, 3, 2), log_std, torch.zeros(2, 3, 2), mask, log_alpha,
                      target_entropy=-2.0)
    out.temperature_loss.backward()
    assert log_std.grad is None or float(log_std.grad.abs().max()) == 0.0
    assert float(log_alpha.grad) != 0.0
    assert GaussianPolicyHead(8, 3).target_entropy == -3.0


# ---------------------------------------------------------------- a tiny training run


@pytest.mark.parametrize("name", ["geodt", "cdt", "pdt"])
def test_a_few_hundred_steps_lower_the_loss(name: str) -> None:
    model = tiny(name).train()
    batch = make_batch(seed=3)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    first = None
    for _ in range(200):
        total, terms = model.loss(batch)
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        first = terms if first is None else first
    model.eval()
    _, last = model.loss(batch)
    assert float(last["loss/nll"]) < float(first["loss/nll"]) - 2.0
    assert float(last["loss/total"]) < float(first["loss/total"]) - 1.0
    if name == "geodt":
        assert float(last["loss/geo"]) < float(first["loss/geo"])


def test_table5_parameter_counts_are_stable() -> None:
    counts = {name: count_parameters(build_model(name, {"state_dim": 39, "act_dim": 2}))
              for name in ("geodt", "cdt", "pdt")}
    assert counts == {"geodt": 970_579, "cdt": 729_990, "pdt": 863_365}


# ---------------------------------------------------------------- the CPU training path


def path_masks() -> tuple[torch.Tensor, torch.Tensor]:
    """`attention_mask` over a 4-token prefix + 8 trajectory tokens: sample 0 has its last 2
    prefix tokens padded, sample 1 its first 4 trajectory tokens (left padding)."""
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[0, 2:4] = False
    valid[1, 4:8] = False
    allowed = transformer.attention_mask(valid)
    return allowed, transformer.additive_bias(allowed, torch.float32)


def test_manual_attention_equals_sdpa_without_dropout() -> None:
    allowed, bias = path_masks()
    g = torch.Generator().manual_seed(0)
    qkv = [torch.randn(3, 2, 12, 8, generator=g, requires_grad=True) for _ in range(3)]
    grad = torch.randn(3, 2, 12, 8, generator=g)
    ours = transformer.manual_attention(*qkv, bias, 0.0)
    ours_grads = torch.autograd.grad(ours, qkv, grad)
    fused = torch.nn.functional.scaled_dot_product_attention(*qkv, attn_mask=allowed)
    fused_grads = torch.autograd.grad(fused, qkv, grad)
    assert torch.allclose(ours, fused, atol=1e-6)
    for a, b in zip(ours_grads, fused_grads, strict=True):
        assert torch.allclose(a, b, atol=1e-5)


def test_cpu_training_path_equals_fused_path_at_p0(monkeypatch: pytest.MonkeyPatch) -> None:
    """The whole transformer (prefix, padded keys, shared bias) through the manual path, forced
    at p = 0 in training mode, against the fused path in eval mode."""
    torch.manual_seed(0)
    model = transformer.CausalTransformer(16, 2, 2, dropout=0.0, max_timestep=50)
    g = torch.Generator().manual_seed(1)
    tokens, prefix = torch.randn(3, 2, 4, 16, generator=g), torch.randn(3, 4, 16, generator=g)
    timesteps = torch.randint(0, 50, (3, 2), generator=g)
    allowed, _ = path_masks()
    prefix_mask, mask = allowed[:, 0, -1, :4].clone(), allowed[:, 0, -1, 4::4].clone()
    assert not prefix_mask.all() and not mask.all()
    fused = model.eval()(tokens, timesteps, mask, prefix, prefix_mask)
    calls = []

    def counted(*args: object) -> torch.Tensor:
        calls.append(1)
        return manual(*args)

    manual = transformer.manual_attention
    monkeypatch.setattr(transformer, "manual_attention", counted)
    monkeypatch.setattr(transformer, "uses_cpu_training_path",
                        lambda x, training, p: training and x.device.type == "cpu")
    ours = model.train()(tokens, timesteps, mask, prefix, prefix_mask)
    assert len(calls) == 2  # one per layer
    assert torch.allclose(ours, fused, atol=1e-5)


@pytest.mark.parametrize("p", [0.1, 0.5, 0.9])
def test_keep_mask_drop_rate(p: float) -> None:
    torch.manual_seed(0)
    n = 2**24
    exact = round(p * 2**16) / 2**16  # the mask's drop probability, by construction
    assert abs(exact - p) <= 2**-17
    mask = keep_mask((n,), p, torch.float64)
    assert set(torch.unique(mask).tolist()) <= {0.0, 1.0}
    dropped = 1.0 - mask.mean().item()
    # 6 standard deviations of the drop rate of n independent draws (about 4e-4 at p = 0.5).
    assert abs(dropped - exact) < 6 * math.sqrt(p * (1 - p) / n)


def test_fast_dropout_scales_kept_values() -> None:
    torch.manual_seed(0)
    p, n = 0.1, 2**22
    x = torch.ones(n, requires_grad=True)
    drop = FastDropout(p).train()
    y = drop(x)
    assert torch.unique(y).tolist() == pytest.approx([0.0, 1 / (1 - p)])
    assert abs(y.mean().item() - 1.0) < 6 * math.sqrt(p / (1 - p) / n)  # E[y] = x
    y.sum().backward()
    assert torch.equal(x.grad, y.detach())  # the gradient passes through the same mask
    assert torch.equal(drop.eval()(x), x)


def test_manual_attention_dropout_scales_kept_weights() -> None:
    """With v = I the output is the dropped weight matrix: every allowed weight is either 0 or
    its undropped value / (1 - p), and a fraction p of them is 0."""
    torch.manual_seed(0)
    p, L = 0.1, 16
    valid = torch.rand(64, L) > 0.2
    bias = transformer.additive_bias(transformer.attention_mask(valid), torch.float32)
    q, k = torch.randn(64, 4, L, L), torch.randn(64, 4, L, L)
    v = torch.eye(L).expand(64, 4, L, L)
    w = transformer.manual_attention(q, k, v, bias, 0.0)
    out = transformer.manual_attention(q, k, v, bias, p)
    kept, allowed = out != 0, w > 0
    assert not (kept & ~allowed).any()
    assert torch.allclose(out[kept], w[kept] / (1 - p), rtol=1e-5, atol=0)
    n = int(allowed.sum())
    rate = 1 - kept[allowed].double().mean().item()
    assert abs(rate - p) < 6 * math.sqrt(p * (1 - p) / n)


def test_dropout_is_seeded() -> None:
    model = tiny("cdt", dropout=0.1).train()
    batch = make_batch()

    def run(seed: int) -> torch.Tensor:
        torch.manual_seed(seed)
        return model(batch).action_mean

    assert torch.equal(run(3), run(3))
    assert not torch.allclose(run(3), run(4))
    assert not torch.allclose(run(3), model.eval()(batch).action_mean)


@pytest.mark.parametrize(("name", "overrides"), ALL_MODELS, ids=ALL_IDS)
def test_padding_and_causality_with_dropout(name: str, overrides: dict) -> None:
    """The existing padding and causality checks in training mode, dropout 0.1 (the CPU training
    path); the same seed before each forward gives both the same dropout masks."""
    model = tiny(name, dropout=0.1, **overrides).train()

    def run(batch: ModelBatch) -> torch.Tensor:
        torch.manual_seed(11)
        return model(batch).action_mean

    batch = make_batch()
    real = batch.mask
    assert torch.allclose(run(batch)[real], run(perturb_padding(batch))[real], atol=1e-5)
    batch, t = make_batch(pad=False), 2
    future = torch.zeros(B, H, dtype=torch.bool)
    future[:, t + 1:] = True
    g = torch.Generator().manual_seed(5)
    acts = torch.where(future[..., None] | (torch.arange(H) == t)[None, :, None],
                       torch.randn(batch.actions.shape, generator=g) * 3, batch.actions)
    other = batch.replace(actions=acts, returns_to_go=torch.where(
        future, batch.returns_to_go + 3, batch.returns_to_go))
    a, b = run(batch), run(other)
    assert torch.allclose(a[:, : t + 1], b[:, : t + 1], atol=1e-5)
    assert not torch.allclose(a[:, t + 1], b[:, t + 1], atol=1e-4)


@pytest.mark.parametrize("name", ["geodt", "cdt", "pdt"])
def test_osrl_init_starts_every_layer_small_and_pytorch_init_leaves_them(name: str) -> None:
    """`model.init=osrl`: Linear and Embedding weights N(0, 0.02), biases 0, LayerNorms 1 / 0;
    the timestep embedding of PyTorch's own init (`model.init=pytorch`) is N(0, 1). PyTorch's is
    the default of every Transformer (docs/model.md, "Initialisation")."""
    start = {k: v for k, v in TINY.items() if k != "init"}
    torch.manual_seed(0)
    osrl = build_model(name, {**start, "init": "osrl"})
    torch.manual_seed(0)
    pytorch = build_model(name, start)  # the default
    for model, scale in ((osrl, 0.02), (pytorch, 1.0)):
        table = model.transformer.timestep_embedding.weight.detach()
        assert float(table.std()) == pytest.approx(scale, rel=0.15)
    for module in osrl.modules():
        if isinstance(module, torch.nn.Linear) and module.weight.numel() >= 16:
            assert float(module.weight.detach().std()) == pytest.approx(0.02, rel=0.5)
            assert module.bias is None or not module.bias.any()
        if isinstance(module, torch.nn.LayerNorm):
            assert bool((module.weight == 1).all()) and not module.bias.any()
    with pytest.raises(ValueError, match="init must be one of pytorch, osrl"):
        build_model(name, {**TINY, "init": "xavier"})


def test_osrl_init_resets_layers_moved_off_their_start() -> None:
    """Every parameter set to 3 first: `pytorch` leaves them; `osrl` draws Linear and Embedding
    weights from N(0, 0.02) (100,000 draws each: mean within 0.002 of 0), zeroes the Linear
    bias and sets the LayerNorm back to weight 1, bias 0."""
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Embedding(500, 200), torch.nn.Linear(200, 500),
                                torch.nn.LayerNorm(500))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.fill_(3.0)
    apply_init(model, "pytorch")
    assert all(bool((p == 3).all()) for p in model.parameters())
    apply_init(model, "osrl")
    embedding, linear, norm = model
    for weight in (embedding.weight.detach(), linear.weight.detach()):
        assert abs(float(weight.mean())) < 0.002
        assert float(weight.std()) == pytest.approx(0.02, rel=0.05)
    assert not linear.bias.any()
    assert bool((norm.weight == 1).all()) and not norm.bias.any()
