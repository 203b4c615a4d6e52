"""The gradient-conflict diagnostic of App. B.2 (Table 3): eval mode, pair statistics, averaging."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from geodt.dataset.errors import MetadataError
from geodt.train.diagnostics import (
    average_last,
    gradient_conflict,
    read_gradient_log,
    shared_parameters,
    task_gradient,
    task_gradients,
)
from geodt.train.models import CDTConfig, GeoDTConfig, build_model, random_batch
from geodt.train.trainer import train_with_overrides
from tests.conftest import make_manifest, tiny_sections


def test_gradient_conflict_by_hand() -> None:
    values = gradient_conflict([torch.tensor([1.0, 0.0]), torch.tensor([-1.0, 0.0]),
                                torch.tensor([0.0, 2.0])])
    assert values["cosine_mean"] == pytest.approx(-1 / 3)
    assert values["negative_pair_ratio"] == pytest.approx(1 / 3)
    assert values["grad_norm_mean"] == pytest.approx(4 / 3)


def test_opposite_gradients_are_all_negative_pairs() -> None:
    g = torch.tensor([0.5, -2.0, 1.0])
    values = gradient_conflict([g, -g])
    assert values == {"cosine_mean": pytest.approx(-1.0), "negative_pair_ratio": 1.0,
                      "grad_norm_mean": pytest.approx(math.sqrt(5.25))}
    same = gradient_conflict([g, 3 * g, g])
    assert same["cosine_mean"] == pytest.approx(1.0) and same["negative_pair_ratio"] == 0.0


def test_the_shared_parameters_are_geodts_gate_and_context_else_the_fallbacks() -> None:
    """GeoDT's geometric parameters (the gate of eq. 3 and the context of eq. 7-12) are taken
    even though it has a transformer too; CDT, without them, gives its state embedding and
    transformer."""
    geodt = build_model("geodt", GeoDTConfig(state_dim=6, act_dim=2, embed_dim=32, n_layers=1,
                                             context=5, prompt=4))
    names = {id(p): n for n, p in geodt.named_parameters()}
    chosen = sorted(names[id(p)] for p in shared_parameters(geodt))
    assert chosen and all(n.startswith(("gate.", "context.")) for n in chosen)
    assert any(n.startswith("transformer.") for n in names.values())
    assert len(chosen) == sum(n.startswith(("gate.", "context.")) for n in names.values())
    cdt = build_model("cdt", CDTConfig(state_dim=6, act_dim=2, embed_dim=32, n_layers=1,
                                       context=5))
    cdt_names = {id(p): n for n, p in cdt.named_parameters()}
    assert {cdt_names[id(p)].split(".")[0] for p in shared_parameters(cdt)} == {
        "embed_state", "transformer"}


def test_one_batch_twice_gives_cosine_one_in_eval_mode() -> None:
    torch.manual_seed(0)
    model = build_model("geodt", GeoDTConfig(state_dim=6, act_dim=2, embed_dim=32, n_layers=1,
                                             dropout=0.1, context=5, prompt=4))
    batch = random_batch(8, 5, 4, 6, 2, torch.Generator().manual_seed(1))
    params = shared_parameters(model)
    model.train()
    a, b = task_gradients(model, [batch, batch], params)
    assert float(torch.nn.functional.cosine_similarity(a, b, dim=0)) == pytest.approx(1.0,
                                                                                      abs=1e-6)
    assert torch.equal(a, b) and model.training  # the caller's mode is restored
    # the same batch twice in train mode: dropout alone turns the gradients apart
    noisy = [task_gradient(model, batch, params) for _ in range(2)]
    assert float(torch.nn.functional.cosine_similarity(*noisy, dim=0)) < 0.99


def test_two_identical_tasks_agree_exactly(tmp_path: Path, car_files) -> None:
    run = car_files["SafetyCarRun-v0"]
    sections = tiny_sections(steps=10, gradient_diagnostic=True, diagnostic_every=5)
    sections["model"]["dropout"] = 0.1
    manifest = make_manifest(tmp_path, {"SafetyCarRun-v0": run, "copy": run}, **sections)
    train_with_overrides(manifest, [], out=tmp_path / "diag")
    rows = read_gradient_log(tmp_path / "diag" / "gradients.csv")
    assert [r["step"] for r in rows] == [5, 10]
    for row in rows:
        assert row["cosine_mean"] == pytest.approx(1.0, abs=1e-6)
        assert row["negative_pair_ratio"] == 0.0 and row["grad_norm_mean"] > 0


def test_gradient_diagnostic_is_logged(tmp_path: Path, car_files) -> None:
    sections = tiny_sections(steps=10, gradient_diagnostic=True, diagnostic_every=5)
    manifest = make_manifest(tmp_path, car_files, **sections)
    train_with_overrides(manifest, [], out=tmp_path / "diag")
    text = (tmp_path / "diag" / "gradients.csv").read_text().splitlines()
    assert text[0] == "step,cosine_mean,negative_pair_ratio,grad_norm_mean"
    rows = read_gradient_log(tmp_path / "diag" / "gradients.csv")
    # one pair of tasks: the ratio is 1 exactly when the cosine is negative, else 0
    for row in rows:
        assert row["negative_pair_ratio"] == float(row["cosine_mean"] < 0)


def test_a_run_is_the_mean_of_its_last_ten_points(tmp_path: Path) -> None:
    lines = ["step,cosine_mean,negative_pair_ratio,grad_norm_mean"]
    # steps 1..12 written out of order; the last ten are steps 3..12
    for step in [*range(3, 13), 1, 2]:
        cosine = "nan" if step == 12 else str(step / 100)
        lines.append(f"{step},{cosine},{1.0 if step % 2 else 0.0},{100.0 if step < 3 else 1.0}")
    path = tmp_path / "gradients.csv"
    path.write_text("\n".join(lines) + "\n")
    values = average_last(read_gradient_log(path))
    assert values["cosine_mean"] == pytest.approx(sum(range(3, 12)) / 9 / 100)  # NaN left out
    assert values["negative_pair_ratio"] == pytest.approx(0.5)
    assert values["grad_norm_mean"] == pytest.approx(1.0)
    assert average_last(read_gradient_log(path), points=12)["grad_norm_mean"] == \
        pytest.approx((200 + 10) / 12)


@pytest.mark.parametrize("text, key", [
    ("step,cosine_mean,grad_norm_mean\n1,0.1,1.0\n", "negative_pair_ratio"),
    ("step,cosine_mean,negative_pair_ratio,grad_norm_mean\n1,0.1,x,1.0\n", "line 2"),
])
def test_a_bad_gradient_log_is_refused_by_name(tmp_path: Path, text: str, key: str) -> None:
    path = tmp_path / "gradients.csv"
    path.write_text(text)
    with pytest.raises(MetadataError, match=key):
        read_gradient_log(path)
