"""Table 3 of `geodt report`: the gradient-conflict diagnostic of multi-task runs (App. B.2)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.report.build import write_report
from geodt.report.load import load_gradients, load_runs
from geodt.report.tables import table3
from tests.conftest import GEODT_CAR, GEODT_REFS, one_error_line, write_eval

HEADER = "step,cosine_mean,negative_pair_ratio,grad_norm_mean"


def write_gradients(run_dir: Path, cosine: float, ratio: float, norm: float,
                    early: int = 2) -> None:
    """`early` logging points far from the given values, then ten at them (App. B.2 keeps
    the last ten)."""
    rows = [f"{step},-0.9,1.0,1000.0" for step in range(1, early + 1)]
    rows += [f"{step},{cosine},{ratio},{norm}" for step in range(early + 1, early + 11)]
    (run_dir / "gradients.csv").write_text("\n".join([HEADER, *rows]) + "\n")


@pytest.fixture
def diagnosed(tmp_path: Path) -> list[Path]:
    """GeoDT and GeoDT w/o decomposition on two Car tasks, two seeds each, with diagnostics;
    a single-task run with one too (not part of Table 3)."""
    dirs = []
    for seed, (cos, ratio, norm) in enumerate([(0.05, 0.40, 5.0), (0.03, 0.42, 6.0)]):
        dirs.append(write_eval(tmp_path, f"geodt-{seed}", "geodt", GEODT_CAR, seed))
        write_gradients(dirs[-1], cos, ratio, norm)
    for seed, (cos, ratio, norm) in enumerate([(-0.02, 0.70, 0.08), (-0.04, 0.80, 0.07)]):
        dirs.append(write_eval(tmp_path, f"nodecomp-{seed}", "geodt", GEODT_CAR, seed,
                               decomposition=False))
        write_gradients(dirs[-1], cos, ratio, norm)
    run_only = {("car", "run"): GEODT_REFS[("car", "run")]}
    single = write_eval(tmp_path, "geodt-run", "geodt", run_only)
    write_gradients(single, 0.9, 0.0, 9.0)
    return [*dirs, single]


def test_table3_averages_the_last_ten_points_then_the_seeds(diagnosed: list[Path]) -> None:
    table = table3(load_gradients(load_runs(diagnosed)))
    assert table is not None
    assert table.headers == ["Method", "Cosine ↑", "Neg. Ratio ↓", "Grad Norm ↑"]
    assert table.groups == [[("", 1), ("Car", 3)]]
    assert [[c.text for c in row] for row in table.rows] == [
        ["GeoDT", "0.0400 ± 0.0100", "0.4100 ± 0.0100", "5.500 ± 0.500"],
        ["GeoDT w/o decomposition", "-0.0300 ± 0.0100", "0.7500 ± 0.0500",
         "0.075 ± 0.005"]]
    assert "GeoDT car: 2 run(s), n = 2" in table.note and "last 10 logging points" in table.note


def test_report_prints_table3(diagnosed: list[Path], tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["report", *map(str, diagnosed), "--out",
                                      str(tmp_path / "report")])
    assert result.exit_code == 0, result.output
    assert "### Table 3: gradient conflict on the shared geometric branch" in result.stdout
    assert "| GeoDT w/o decomposition | -0.0300 +/- 0.0100 | 0.7500 +/- 0.0500 | " \
        "0.075 +/- 0.005 |" in result.stdout
    tex = write_report(diagnosed, tmp_path / "tex", "latex").files[0].read_text()
    assert r"Neg. Ratio $\downarrow$" in tex


def test_the_papers_table3_follows_ours(diagnosed: list[Path], tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["report", *map(str, diagnosed), "--out",
                                      str(tmp_path / "report"), "--paper"])
    assert result.exit_code == 0, result.output
    paper = result.stdout.split("### Table 3 in the paper")[1]
    assert "| GeoDT w/o decomposition | -0.0300 | 0.7500 | 0.079 |" in paper
    assert "| GeoDT | 0.0420 | 0.4113 | 5.386 |" in paper


def test_runs_without_diagnostics_have_no_table3(tmp_path: Path) -> None:
    plain = write_eval(tmp_path, "geodt", "geodt", GEODT_CAR)
    assert "Table 3" not in write_report([plain], tmp_path / "report").markdown


def test_a_broken_gradient_log_is_one_error(diagnosed: list[Path], tmp_path: Path) -> None:
    (diagnosed[0] / "gradients.csv").write_text("step,cosine_mean\n1,0.5\n")
    result = CliRunner().invoke(app, ["report", *map(str, diagnosed), "--out",
                                      str(tmp_path / "report")])
    one_error_line(result, "gradients.csv", "negative_pair_ratio", "missing column")
