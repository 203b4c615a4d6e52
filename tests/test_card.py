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
    FILTER_RECORD,
    PAPER_TITLE,
    collect_record,
    record_path,
    write_card,
)
from geodt.dataset.errors import MetadataError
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


def test_how_it_was_made_is_told_from_the_filter_record_alone(ball_file: Path) -> None:
    selection = {"source_episodes": 120, "after_warmup": 100, "after_plateau": 80,
                 "plateau": 0.9, "cost_max": 40, "release_filter": True, "kept": [1, 2, 3]}
    record_path(ball_file, FILTER_RECORD).write_text(json.dumps(selection))
    card = write_card(ball_file).read_text()
    assert ("## How it was made\n\nOf the runs' 120 episodes, 100 end after each run's warm-up; "
            "80 after the plateau cut at 0.9 of each run's final return; episodes above the "
            "cost cap 40 are left out; DSRL's release filter selects; 3 are kept.") in card
    selection.update(release_filter=False, plateau=None, cost_max=None,
                     grid_filter={"reward_bins": 10, "cost_bins": 5, "max_per_cell": 7})
    record_path(ball_file, FILTER_RECORD).write_text(json.dumps(selection))
    assert ("Of the runs' 120 episodes, 100 end after each run's warm-up; a 10 x 5 grid filter "
            "keeps at most 7 per cell; 3 are kept.") in write_card(ball_file).read_text()


def test_the_threshold_table_escapes_its_cells(ball_file: Path) -> None:
    rows = [("5", "12", "300.0 ± 20.0", "4.0 ± 1.0"), ("a|b", "1", "-", "-")]
    record_path(ball_file, COLLECT_RECORD).write_text(collect_record("geodt collect", {}, rows))
    card = write_card(ball_file).read_text()
    assert "| 5 | 12 | 300.0 +/- 20.0 | 4.0 +/- 1.0 |" in card
    assert "| a\\|b | 1 | - | - |" in card


def test_the_best_safe_reward_is_the_best_of_the_safe_episodes(tmp_path: Path,
                                                               ball_run: Trajectories) -> None:
    columns = {name: values.copy() for name, values in ball_run.columns.items()}
    returns = ball_run.episode_sums("rewards")
    best = int(returns.argmax())
    columns["costs"][ball_run.starts[best]:ball_run.ends[best]] = 1.0  # 100 > kappa 10
    path = tmp_path / "unsafe-best.hdf5"
    io.write(path, Trajectories(columns, ball_run.meta, ball_run.episode_meta))
    safe_best = max(r for i, r in enumerate(returns) if i != best)
    assert f"{safe_best:.1f}" != f"{returns.max():.1f}"  # the two columns can tell them apart
    card = write_card(path).read_text()
    assert f"| 66.7% | {safe_best:.1f} | {returns.max():.1f} |" in card


def test_a_record_that_is_not_an_object_is_refused(ball_file: Path) -> None:
    record_path(ball_file, COLLECT_RECORD).write_text("[1, 2]")
    with pytest.raises(MetadataError, match="expected a JSON object"):
        write_card(ball_file)
