"""`geodt collect` against a hostile user: run records that point out of their run or no longer
match their shards, a manifest entry pinned to other data, sweeps too long to be meant, and
signals that arrive while a long queue of runs waits."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
import yaml
from click.testing import Result
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.config import MAX_RUNS, CollectConfig, CollectSettings
from tests.conftest import cli_error, one_error_line
from tests.processes import live_members

# Two runs (thresholds 5 and 10) of one rollout each: one shard per run, two episodes.
TINY = ["--robot", "ball", "--task", "run", "--steps", "256", "--envs", "2", "--n-steps", "128",
        "--no-grid-filter", "--warmup", "0"]
RUN = Path("runs") / "limit-5-seed-0"
OTHER = Path("runs") / "limit-10-seed-0"
SHARD = Path("shards") / "shard-00000.hdf5"


def collect(out: Path, *extra: str, manifest: Path | None = None) -> Result:
    """`geodt collect` of the two tiny runs into `out` (manifest `out/m.yaml` unless given)."""
    where = ["--manifest", str(manifest)] if manifest else ["--manifest", str(out / "m.yaml")]
    return CliRunner().invoke(app, ["collect", *TINY, "--thresholds", "5,10", "--out", str(out),
                                    *where, *extra])


def pinned_hash(manifest: Path) -> str:
    """The content hash the manifest gives `ball-run`."""
    [entry] = [e for e in yaml.safe_load(manifest.read_text())["datasets"] if e["id"] == "ball-run"]
    return entry["content_hash"]


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished sweep of the two tiny runs, merged once; tests change copies of it."""
    out = tmp_path_factory.mktemp("finished") / "sweep"
    result = collect(out)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture
def sweep(finished: Path, tmp_path: Path) -> Path:
    """A copy of the finished sweep in this test's folder."""
    return Path(shutil.copytree(finished, tmp_path / "sweep", symlinks=True))


def edit_done(run: Path, **changes: object) -> None:
    """Change keys of a run's done.json (a value None removes the key)."""
    done = run / "done.json"
    record = json.loads(done.read_text())
    record.update(changes)
    done.write_text(json.dumps({k: v for k, v in record.items() if v is not None}))


def test_a_copied_sweep_merges_its_own_shards(finished: Path, sweep: Path) -> None:
    """done.json lists each shard inside its run folder, so a copy (or a moved sweep) reads
    its own shards: the same data, entered again under the same hash."""
    record = json.loads((sweep / RUN / "done.json").read_text())
    assert record["shards"] == [SHARD.as_posix()] and len(record["shard_sha256"]) == 1
    result = collect(sweep)
    assert result.exit_code == 0, result.output
    assert pinned_hash(sweep / "m.yaml") == pinned_hash(finished / "m.yaml")


@pytest.mark.parametrize("how", ["parent", "absolute", "symlink"])
@pytest.mark.parametrize("resume", [False, True])
def test_a_shard_outside_its_run_is_refused(sweep: Path, tmp_path: Path, how: str,
                                            resume: bool) -> None:
    """A shard path of done.json that leaves the run's shards folder (`..`, an absolute path,
    a symlink) is refused naming done.json and the key, though the file outside holds the very
    bytes recorded (so no hash could tell)."""
    outside = Path(shutil.copy(sweep / RUN / SHARD, tmp_path / "outside.hdf5"))
    if how == "parent":
        edit_done(sweep / RUN, shards=["../../../outside.hdf5"])
    elif how == "absolute":
        edit_done(sweep / RUN, shards=[str(outside)])
    else:
        (sweep / RUN / SHARD).unlink()
        (sweep / RUN / SHARD).symlink_to(outside)
    manifest = (sweep / "m.yaml").read_bytes()
    result = collect(sweep, *(["--resume"] if resume else []))
    one_error_line(result, str(sweep / RUN / "done.json"), "shards[0]", "leads outside")
    assert (sweep / "m.yaml").read_bytes() == manifest


def _forge_rewards(shard: Path) -> None:
    with h5py.File(shard, "r+") as handle:
        handle["rewards"][:] = handle["rewards"][:] + 1.0


@pytest.mark.parametrize("how", ["another-runs-copy", "forged-rewards"])
def test_a_changed_shard_is_refused(sweep: Path, how: str) -> None:
    """A shard replaced by another run's, or with forged rewards, no longer has the sha256
    its run recorded on writing it: refused naming the shard, the manifest left alone."""
    shard = sweep / OTHER / SHARD
    if how == "another-runs-copy":
        shutil.copy(sweep / RUN / SHARD, shard)
    else:
        _forge_rewards(shard)
    manifest = (sweep / "m.yaml").read_bytes()
    one_error_line(collect(sweep), f"{shard}: sha256: ", "changed or replaced")
    assert (sweep / "m.yaml").read_bytes() == manifest


def test_a_record_without_hashes_is_refused_until_its_run_resumes(finished: Path,
                                                                  sweep: Path) -> None:
    """A done.json written before runs recorded shard hashes (absolute shard paths, no
    `shard_sha256`) is refused with what to do; doing it records the hashes and merges the
    same data."""
    edit_done(sweep / RUN, shards=[str(sweep / RUN / SHARD)], shard_sha256=None)
    one_error_line(collect(sweep), "done.json: shard_sha256: missing", "--resume")
    (sweep / RUN / "done.json").unlink()
    result = collect(sweep, "--resume")
    assert result.exit_code == 0, result.output
    assert len(json.loads((sweep / RUN / "done.json").read_text())["shard_sha256"]) == 1
    assert pinned_hash(sweep / "m.yaml") == pinned_hash(finished / "m.yaml")


@pytest.mark.parametrize("resumes, problem", [(None, None), (2, None), (-1, "resumes"),
                                             ("1", "resumes"), (1.5, "resumes")])
def test_a_record_s_resume_count_is_read_and_checked(sweep: Path, resumes: object,
                                                     problem: str | None) -> None:
    """done.json counts the run's resumes (a record from before the count reads as 0, none);
    the merged dataset's collect record lists the runs that had any."""
    edit_done(sweep / RUN, resumes=resumes)
    result = collect(sweep)
    if problem is not None:
        one_error_line(result, "done.json: resumes", "whole number >= 0")
        return
    assert result.exit_code == 0, result.output
    [record] = sweep.glob("*.collect.json")
    expected = {} if resumes is None else {RUN.name: resumes}
    assert json.loads(record.read_text())["resumed"] == expected


def test_a_pinned_entry_of_other_data_is_kept_without_force(sweep: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    """Collecting inside a repository whose manifests/collected.yaml pins `ball-run` to other
    data (the default --manifest) leaves that entry as it is unless --force."""
    monkeypatch.chdir(tmp_path)
    raw = yaml.safe_load((sweep / "m.yaml").read_text())
    ours = raw["datasets"][0]["content_hash"]
    raw["datasets"][0]["content_hash"] = "ab" * 32
    pinned = tmp_path / "manifests" / "collected.yaml"
    pinned.parent.mkdir()
    pinned.write_text(yaml.safe_dump(raw))
    before = pinned.read_bytes()
    args = ["collect", *TINY, "--thresholds", "5,10", "--out", str(sweep)]
    one_error_line(CliRunner().invoke(app, args), "manifests/collected.yaml: ball-run",
                   "abababababababab", "--force")
    assert pinned.read_bytes() == before
    result = CliRunner().invoke(app, [*args, "--force"])
    assert result.exit_code == 0, result.output
    assert pinned_hash(pinned) == ours


@pytest.mark.parametrize("extra,fragment", [
    (["--seeds", "100000"], "--seeds 100000 x 4 sweep points = 400000 runs"),
    (["--seeds", str(MAX_RUNS // 4 + 1)], f"= {MAX_RUNS + 4} runs; expected at most {MAX_RUNS}"),
    (["--thresholds", ",".join(str(t) for t in range(MAX_RUNS + 1))],
     f"--seeds 1 x {MAX_RUNS + 1} sweep points"),
])
def test_a_sweep_past_the_run_bound_is_refused(tmp_path: Path, extra: list[str],
                                               fragment: str) -> None:
    """More runs than MAX_RUNS are refused before any folder is made. A later option is bad
    too (checked after the bound), so that a collect without the bound is refused at once by
    that option rather than started."""
    out = tmp_path / "sweep"
    cli_error(["collect", "--robot", "ball", "--task", "run", "--out", out, "--lagrangian",
               "none", *extra], fragment)
    assert not out.exists()
    CollectConfig("ball", "run", CollectSettings(seeds=MAX_RUNS // 4)).check()  # the bound


def test_a_long_sweep_draws_a_bar_only_for_each_run_in_progress() -> None:
    """Past MAX_BARS runs, only the runs in progress have a visible bar (rich draws every
    visible bar while holding the lock the collector's loop needs)."""
    from rich.console import Console

    from geodt.collect.progress import MAX_BARS, SweepProgress

    def states(running: set[int], finished: set[int]) -> list[dict]:
        return [{"run_id": f"r{i}", "label": f"r{i}", "total": 100,
                 "timesteps": 50 if i in running else 100 if i in finished else 0}
                for i in range(MAX_BARS + 1)]

    with SweepProgress(Console(file=open(os.devnull, "w"))) as bars:
        bars.update(states({0, 1}, set()))
        bars.update(states({2}, {0, 1}))
        visible = [task.description for task in bars.progress.tasks if task.visible]
    assert visible == ["sweep", "r2"]


def test_the_bars_count_each_run_up_to_its_total_and_the_sweep_over_all() -> None:
    """Exactly MAX_BARS runs all have a bar; one more, and runs not in progress get none (not a
    hidden one); a run past its total counts as its total; the sweep bar sums them."""
    from rich.console import Console

    from geodt.collect.progress import MAX_BARS, SweepProgress

    def states(count: int) -> list[dict]:
        steps = [150, 50] + [0] * (count - 2)  # the first run overshot its 100 steps
        return [{"run_id": f"r{i}", "label": f"r{i}", "total": 100, "timesteps": steps[i]}
                for i in range(count)]

    # every run: r0 at its total, r1 at 60; past MAX_BARS: r1 alone (r0 is done)
    for count, first_bars in ((MAX_BARS, [100, 60]), (MAX_BARS + 1, [60])):
        with SweepProgress(Console(file=open(os.devnull, "w"))) as bars:
            bars.update(states(count))
            bars.update([{**s, "timesteps": s["timesteps"] + 10 * (i == 1)}
                         for i, s in enumerate(states(count))])
            sweep, *runs = bars.progress.tasks
        assert len(runs) == (count if count == MAX_BARS else 1), count
        assert [run.completed for run in runs[:2]] == first_bars
        assert (sweep.total, sweep.completed) == (100 * count, 100 + 60)


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a shell's background job starts ignoring it


@pytest.mark.parametrize("sig,group", [
    pytest.param(signal.SIGINT, True, id="ctrl-c"),
    pytest.param(signal.SIGINT, False, id="sigint"),
    pytest.param(signal.SIGTERM, False, id="sigterm"),
    pytest.param(signal.SIGTERM, True, id="sigterm-group")])
def test_a_signal_stops_a_long_queue(tmp_path: Path, sig: int, group: bool) -> None:
    """200 runs on 2 workers (far more than the test can wait for): Ctrl-C (SIGINT to the
    group), SIGINT to the collector, SIGTERM to it or to its group (as `timeout` sends it)
    stop the collect at once, exit 130 with no traceback and leave no process behind (no
    worker, fork server or resource tracker)."""
    out = tmp_path / "sweep"
    args = ["collect", *TINY, "--thresholds", "5", "--steps", "1024", "--seeds", "200",
            "--jobs", "2", "--out", str(out), "--manifest", str(out / "m.yaml")]
    proc = subprocess.Popen([sys.executable, "-m", "geodt", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_default_sigint)
    started = [out / "runs" / f"limit-5-seed-{seed}" / "progress.json" for seed in (0, 1)]
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not all(p.exists() for p in started):
        time.sleep(0.1)
    try:
        assert all(p.exists() for p in started), "both workers should have started a run"
        os.killpg(proc.pid, sig) if group else proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130 and "interrupted" in stderr, stderr[-2000:]
    assert "Traceback" not in stderr and "Error" not in stderr, stderr[-2000:]
    assert len(list(out.glob("runs/*/done.json"))) < 200
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and live_members(proc.pid):
        time.sleep(0.1)
    assert live_members(proc.pid) == []


def test_a_sweep_folder_outside_the_data_root_is_refused_before_any_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The dataset's manifest entry records its file relative to the data root, so a sweep
    folder outside it is refused at once, not after hours of collection."""
    root = tmp_path / "root"
    root.mkdir()
    monkeypatch.setenv("GEODT_DATA", str(root))
    out = tmp_path / "elsewhere" / "sweep"
    one_error_line(collect(out), "is outside the data root", str(out))
    assert not out.exists()
