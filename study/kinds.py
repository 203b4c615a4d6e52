"""The kinds of study pieces as one table: each kind's builder and runner, and the facts the plan,
the launcher and the status read of it.

| kind | builder | runner | outputs recorded | units (built-in rate /s) | its folder |
|---|---|---|---|---|---|
| collect | `build_collect` | `geodt collect` | dataset, manifest | env steps (890) | its own |
| fetch | `build_fetch` | `geodt dataset fetch` | dataset, manifest | - (a download) | shared |
| data | `build_data` | in-process | manifests | datasets (2) | shared |
| train | `build_train` | `geodt train` | checkpoints, config | samples (1070) | its own |
| eval | `build_eval` | `geodt eval` | eval.json | episodes (1.0) | shared |
| sweep | `build_sweep` | `geodt eval --sweep-costs` | sweep.json | episodes (0.9) | shared |
| report | `build_report` | `geodt report` | report.md / .tex | runs (0.3) | shared |

A kind that owns its folder (collect, train) resumes the work it finds there; its folder holding
work no study recorded makes the piece stale, and a forced redo empties it. Only training asks
Ray for GPUs. The built-in rates are explained in study/status.py.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import yaml

from geodt.core.names import snapshot_step
from geodt.dataset.manifest import load_manifest
from geodt.study import build
from geodt.study.commands import RunContext, run_data, run_geodt
from geodt.study.piece import Piece, record_names
from geodt.study.spec import StudyError

Runner = Callable[[Piece, list[str], RunContext, IO[bytes]], tuple[int, str]]
Outputs = tuple[list[Path], dict[str, Any]]


@dataclass(frozen=True)
class PieceKind:
    """What one kind of piece is made by, run by, and leaves behind."""

    name: str
    build: Callable[..., Any]  # the builder in study/build.py (its arguments per stage)
    run: Runner
    outputs: Callable[[Piece], Outputs]  # a finished piece's outputs, and what later ones read
    rate: float | None  # built-in units of work per second (None: no estimate)
    overhead: float = 0.0  # seconds a piece takes besides its units (a process starting)
    run_args: Callable[[Piece], list[str]] = lambda piece: list(piece.args)
    makes: Callable[[Any], bool] | None = None  # producers: whether it makes a pending dataset
    own_folder: bool = False  # the folder holds its work (resumed; emptied by a forced redo)
    has_work: Callable[[Piece], bool] = lambda piece: False  # work there that it would resume
    made: tuple[str, ...] = ()  # in a shared folder: the files a forced redo removes
    evaluated: bool = False  # a trained run: evaluations follow each of its pieces
    reported: bool = False  # built per trained run; the report reads its results
    gpus: bool = False  # asks Ray for `resources.train_gpus`


def _dataset_outputs(piece: Piece) -> Outputs:
    manifest = load_manifest(piece.extra["manifest"], verify=False)
    entry = manifest.entry(piece.extra["dataset"])
    return [entry.resolved_path(), Path(piece.extra["manifest"])], {"entry": entry.to_dict()}


def _data_outputs(piece: Piece) -> Outputs:
    singles = sorted(Path(piece.extra["singles"]).glob("*.yaml")) \
        if piece.extra["references"] else []
    return [Path(piece.extra["manifest"]), *singles], {}


def _train_outputs(piece: Piece) -> Outputs:
    """The checkpoints and config of a run, with the snapshots it kept (`step-N.pt`)."""
    check_run_config(piece)
    folder = piece.records.folder
    steps = sorted((step, path) for path in folder.glob("step-*.pt")
                   if (step := snapshot_step(path.name)) is not None)
    return [folder / name for name in ("best.pt", "last.pt", "config.yaml")] + \
        [path for _, path in steps], {}


def _files(*names: str) -> Callable[[Piece], Outputs]:
    """The outputs of a piece that writes some of `names` into its folder; a command that
    exited 0 and wrote none of them fails the piece (it is not done without its results)."""
    def outputs(piece: Piece) -> Outputs:
        folder = piece.records.folder
        found = [folder / n for n in names if (folder / n).exists()]
        if not found:
            raise StudyError(folder, piece.id, f"the command exited 0 but wrote no "
                             f"{' or '.join(names)} here")
        return found, {}
    return outputs


def check_run_config(piece: Piece) -> None:
    """The configuration the run saved must be the one the plan resolved."""
    saved = yaml.safe_load((piece.records.folder / "config.yaml").read_text())
    if saved != piece.config["run"]:
        raise StudyError(piece.records.folder / "config.yaml", None, "the run's resolved "
                         "configuration differs from the study's plan")


def _collect_args(piece: Piece) -> list[str]:
    """`--resume` once its runs are there."""
    resume = ["--resume"] if (piece.records.folder / "runs").is_dir() else []
    return [*piece.args, *resume]


def _train_args(piece: Piece) -> list[str]:
    """`--resume` once a checkpoint is there; else the logs of a run that stopped before its
    first checkpoint go, so that the run starts again in its folder."""
    if (piece.records.folder / "last.pt").exists():
        return [*piece.args, "--resume"]
    _remove_unresumable(piece)
    return list(piece.args)


def _remove_unresumable(piece: Piece) -> None:
    """A run's files (none of them is one of the piece's records, which stay)."""
    from geodt.train.trainer import RUN_FILES

    folder = piece.records.folder
    for name in RUN_FILES:
        path = folder / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def _collect_work(piece: Piece) -> bool:
    """Any file in its folder besides its records."""
    ours = record_names(piece)
    return any(path.name not in ours for path in piece.records.folder.iterdir())


def _train_work(piece: Piece) -> bool:
    """Any of a run's files in its folder."""
    from geodt.train.trainer import RUN_FILES

    return any((piece.records.folder / name).exists() for name in RUN_FILES)


# Seconds a `geodt` piece takes before its work: a process starting, importing torch, pybullet
# and the rest, and reading its data (12-18 s for pieces of almost no work, two at a time beside
# other jobs, on the 2-core machine of 2026-12-24).
STARTUP_S = 12.0

KINDS: dict[str, PieceKind] = {kind.name: kind for kind in (
    PieceKind("collect", build.build_collect, run_geodt, _dataset_outputs, rate=890.0,
              overhead=STARTUP_S,
              run_args=_collect_args, makes=build.makes_collect, own_folder=True,
              has_work=_collect_work),
    PieceKind("fetch", build.build_fetch, run_geodt, _dataset_outputs, rate=None,
              makes=build.makes_fetch),
    PieceKind("data", build.build_data, run_data, _data_outputs, rate=2.0),
    PieceKind("train", build.build_train, run_geodt, _train_outputs, rate=1070.0,
              overhead=STARTUP_S,
              run_args=_train_args, own_folder=True, has_work=_train_work, evaluated=True,
              gpus=True),
    PieceKind("eval", build.build_eval, run_geodt, _files("eval.json"), rate=1.0,
              overhead=STARTUP_S,
              made=("eval.json",), reported=True),
    PieceKind("sweep", build.build_sweep, run_geodt, _files("sweep.json"), rate=0.9,
              overhead=STARTUP_S,
              made=("sweep.json", "sweep-*.png"), reported=True),
    PieceKind("report", build.build_report, run_geodt, _files("report.md", "report.tex"),
              rate=0.3),
)}
PRODUCERS = [kind for kind in KINDS.values() if kind.makes is not None]
PER_RUN = [kind for kind in KINDS.values() if kind.reported]


def kind_of(piece: Piece) -> PieceKind:
    """The table's entry of a piece's kind."""
    return KINDS[piece.kind]


def producer_for(entry: Any) -> PieceKind:
    """The kind that makes a pending dataset (fetch for a DSRL release, else collect)."""
    return next(kind for kind in PRODUCERS if kind.makes is not None and kind.makes(entry))
