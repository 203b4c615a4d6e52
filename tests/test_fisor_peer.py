"""The FISOR benchmark's plumbing (benchmarks/): the frames its served policy talks in, the parity
verdict and table, and (marked slow; only where `train_bench.ensure_fisor_peer` has built the peer
venv and the clone of FISOR) the authors' code trained a few steps on a tiny file, then served."""

from __future__ import annotations

import io as bytesio
import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import parity_qlearning  # noqa: E402
import train_bench  # noqa: E402
from peer_frames import read_array, write_array  # noqa: E402

PEER_PYTHON = train_bench.PEER_FISOR_VENV / "bin" / "python"


def test_frames_round_trip_and_end() -> None:
    stream = bytesio.BytesIO()
    first, second = np.arange(6, dtype=np.float64).reshape(3, 2), np.zeros((0, 4))
    write_array(stream, first)
    write_array(stream, second)
    stream.seek(0)
    got = read_array(stream)
    assert got is not None and got.dtype == np.float32
    np.testing.assert_array_equal(got, first)
    empty = read_array(stream)
    assert empty is not None and empty.shape == (0, 4)
    assert read_array(stream) is None


def test_frames_cut_short_or_not_2d() -> None:
    stream = bytesio.BytesIO()
    write_array(stream, np.ones((2, 3)))
    for cut in (3, 8 + 5):  # inside the header, inside the values
        with pytest.raises(EOFError):
            read_array(bytesio.BytesIO(stream.getvalue()[:cut]))
    with pytest.raises(ValueError, match="2-D"):
        write_array(bytesio.BytesIO(), np.ones(3))


def rows(rewards: list[float], costs: list[float]) -> list[dict]:
    return [{"seed": i, "normalized_reward": r, "normalized_cost": c}
            for i, (r, c) in enumerate(zip(rewards, costs, strict=True))]


def test_parity_verdict_against_the_larger_spread() -> None:
    # ours: reward 0.5 +/- 0.1, cost 0 +/- 0; theirs: reward 0.6 +/- 0, cost 2 +/- 1.
    results = {"ours": rows([0.4, 0.6], [0.0, 0.0]), "fisor": rows([0.6, 0.6], [1.0, 3.0])}
    held = parity_qlearning.verdicts(results, "fisor")
    assert held == {"normalized_reward": True, "normalized_cost": False}
    text = parity_qlearning.table(results, held, {"ours": "geodt FISOR", "fisor": "theirs"})
    assert "| geodt FISOR | 0.400 / 0.000 | 0.600 / 0.000 | 0.500 +/- 0.100 |" in text
    assert "| theirs |" in text and text.endswith("reward yes, cost no")


def tiny_spec(folder: Path) -> Path:
    """Two random-policy CarRun episodes and a spec naming all their rows."""
    from geodt.collect.random_policy import record_random_episodes
    from geodt.dataset import io

    path = folder / "car-run.hdf5"
    io.write(path, record_random_episodes("SafetyCarRun-v0", 2, seed=0))
    with h5py.File(path, "r") as handle:
        ends = np.flatnonzero(handle["terminals"][()] | handle["timeouts"][()]) + 1
    starts = np.concatenate([[0], ends[:-1]])
    spec = folder / "spec.json"
    spec.write_text(json.dumps({"state_dim": 7, "files": [
        {"path": str(path), "episodes": [[int(s), int(e - s)] for s, e in zip(starts, ends,
                                                                              strict=True)]}]}))
    return spec


@pytest.mark.slow
@pytest.mark.skipif(not (PEER_PYTHON.exists() and (train_bench.FISOR_WORK / "jaxrl5").is_dir()),
                    reason="no FISOR peer (benchmarks/train_bench.py --sections fisor builds it)")
def test_authors_fisor_trains_then_serves(tmp_path: Path) -> None:
    script, fisor = str(train_bench.PEER_FISOR_SCRIPT), str(train_bench.FISOR_WORK)
    out = tmp_path / "params.pickle"
    train = [str(PEER_PYTHON), script, "train", "--fisor", fisor, "--spec",
             str(tiny_spec(tmp_path)), "--steps", "3", "--batch", "16", "--episode-len", "200",
             "--reward-range", "0", "100", "--out", str(out)]
    report = subprocess.run(train, capture_output=True, text=True, timeout=600, check=True)
    assert json.loads(report.stdout.strip().splitlines()[-1])["steps"] == 3
    assert out.is_file() and not list(tmp_path.glob(".params.pickle.*"))
    serve = subprocess.Popen([str(PEER_PYTHON), script, "serve", "--fisor", fisor, "--params",
                              str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL)
    assert serve.stdin is not None and serve.stdout is not None
    write_array(serve.stdin, np.random.default_rng(0).standard_normal((3, 7)))
    actions = read_array(serve.stdout)
    serve.stdin.close()
    assert serve.wait(timeout=120) == 0
    assert actions is not None and actions.shape == (3, 2)
    assert np.all(np.abs(actions) <= 1.0)
