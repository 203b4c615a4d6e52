"""Dataset cards (dataset/card.py, `geodt dataset card`): the statistics, hashes and files of a
dataset written as Markdown, named by manifest id, with its scatter beside."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.dataset import io
from geodt.dataset.card import (
    COLLECT_RECORD,
    PAPER_TITLE,
    collect_record,
    record_path,
    write_card,
)
from geodt.dataset.hashing import file_sha256
from geodt.dataset.manifest import entry_for_file, upsert_entry
from geodt.dataset.model import Trajectories
from geodt.dataset.stats import mean_std, plus_minus

runner = CliRunner()


def test_a_card_states_the_dataset_statistics_and_hashes(ball_file: Path,
                                                         ball_run: Trajectories) -> None:
    card = write_card(ball_file).read_text()
    returns, costs = ball_run.episode_sums("rewards"), ball_run.episode_sums("costs")
    assert np.ptp(returns) > 0  # distinct returns: a wrong mean or std shows
    shown = [plus_minus(*mean_std(v)).replace("±", "+/-") for v in (returns, costs)]
    assert (f"| Ours | 3 | {shown[0]} | {shown[1]} "
            f"| 100.0% | {returns.max():.1f} | {returns.max():.1f} |") in card
    assert "| Paper, Table 4 | 940 | 618.6 +/- 270.1 | 48.7 +/- 23.1 |" in card
    assert f"`{io.content_hash_of(ball_file)}`" in card
    assert f"`{file_sha256(ball_file)}`" in card
    assert "| Episodes | 3 (300 steps) |" in card and "`SafetyBallRun-v0`" in card
    assert "How it was made" not in card  # no collector's records beside it
    assert PAPER_TITLE in card and "License: MIT" in card
    assert (ball_file.parent / "ball-run.hdf5.scatter.png").stat().st_size > 0


def test_cards_of_a_manifest_are_named_by_id(tmp_path: Path, ball_file: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEODT_DATA", str(tmp_path))
    manifest = tmp_path / "m.yaml"
    upsert_entry(manifest, entry_for_file(ball_file, "ball-run-small"))
    out = tmp_path / "cards"
    result = runner.invoke(app, ["dataset", "card", "--manifest", str(manifest), "--out",
                                 str(out)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["ball-run-small.card.md",
                                                     "ball-run-small.scatter.png"]
    text = (out / "ball-run-small.card.md").read_text()
    assert text.startswith("# Dataset card: ball-run-small\n")
    assert "![(reward, cost) of every trajectory](ball-run-small.scatter.png)" in text
    result = runner.invoke(app, ["dataset", "card"])
    assert result.exit_code == 2 and "give dataset files or --manifest FILE" in result.output


@pytest.mark.parametrize("resumed, line", [
    ({}, None),
    ({"limit-10-seed-0": 1, "limit-20-seed-0": 2},
     "Resumed runs: limit-10-seed-0 (1 time), limit-20-seed-0 (2 times)."),
])
def test_the_card_names_the_runs_that_were_resumed(ball_file: Path, resumed: dict,
                                                   line: str | None) -> None:
    """A resumed run's episodes after the resume differ from an uninterrupted collection's:
    the card says which runs were resumed, from the collector's record."""
    record = collect_record("geodt collect --robot ball --task run", {}, [], resumed)
    assert json.loads(record)["resumed"] == resumed
    record_path(ball_file, COLLECT_RECORD).write_text(record)
    card = write_card(ball_file).read_text()
    assert "How it was made" in card
    if line is None:
        assert "Resumed runs" not in card
    else:
        assert line in card and "another content hash" in card
