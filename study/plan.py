"""The plan of a study: every piece, the hash of what makes it, and where it stands.

`make_plan` lists the pieces in the order they can run:

| kind | one per | folder (its records live there) | command |
|---|---|---|---|
| collect | pending collectable dataset | `<data root>/collect/<id>` | `geodt collect` |
| fetch | pending DSRL dataset | `<out>/datasets/<id>` | `geodt dataset fetch` |
| data | family (manifest) | `<out>/manifests` | in-process: checks, writes manifests |
| train | family x method x seed | `<out>/<family>/<method>/seed=<s>` | `geodt train` |
| train | ... x dataset (references) | `<out>/<family>/<method>/task=<id>/seed=<s>` | same |
| eval | trained run | `<run>/eval` | `geodt eval` |
| sweep | multi-task run of a sweep method | `<run>/eval` | `geodt eval --sweep-costs` |
| report | study | `<out>/report` | `geodt report` |

A piece's hash is the sha256 of its kind, its resolved configuration and its inputs: a
dataset's entry (content hash, counts, kappa, reward range) for data and training, the hash of
the run for its evaluations, those of every evaluation for the report. An input that does not
exist yet (a dataset still to collect) leaves the hash open and the piece waiting.

A piece is done when its done marker holds the plan's hash and its outputs are there as
recorded. A marker with another hash, an unfinished attempt of another configuration, or a
collect or run folder that holds files no study recorded makes the piece stale: `study run`
refuses it unless `--force`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geodt.collect.sweep import DEFAULT_THRESHOLDS
from geodt.core.errors import GeodtError
from geodt.dataset.envs import DSRL_RELEASES
from geodt.dataset.manifest import (
    DATA_ROOT_ENV,
    DatasetEntry,
    Manifest,
    PendingEntry,
    data_root,
    parse_manifest,
    read_manifest_text,
)
from geodt.study.records import RecordPaths, is_running, outputs_intact, read_json
from geodt.study.spec import CollectSettings, Family, Method, Study, StudyError

DONE, RUNNING, MISSING, STALE = "done", "running", "missing", "stale"


@dataclass
class Piece:
    """One unit of work: what makes it (`config`, `inputs`), what it needs (`deps`) and the
    `geodt` arguments that make it (`args`; empty for a piece run in-process)."""

    kind: str
    key: str
    records: RecordPaths
    config: dict[str, Any]
    inputs: dict[str, Any] | None
    deps: list[str] = field(default_factory=list)
    args: list[str] = field(default_factory=list)
    units: float = 1.0  # amount of work, for the time estimate (per kind: steps, episodes...)
    extra: dict[str, Any] = field(default_factory=dict)  # what running it needs besides args
    state: str = MISSING
    note: str = ""

    @property
    def id(self) -> str:
        """`<kind> <key>`, e.g. `train car/geodt/seed=0`."""
        return f"{self.kind} {self.key}"

    @property
    def hash(self) -> str | None:
        """sha256 of kind, configuration and inputs; None while an input is unknown."""
        if self.inputs is None:
            return None
        return digest({"kind": self.kind, "config": self.config, "inputs": self.inputs})

    @property
    def command(self) -> str:
        """The command line that makes it (without run-time flags such as `--resume`)."""
        return f"geodt {shlex.join(self.args)}" if self.args else \
            f"(in-process: {self.kind} {self.key})"


@dataclass
class Plan:
    """The pieces of a study in running order, and the environment they run with."""

    study: Study
    pieces: list[Piece]
    env: dict[str, str]

    def piece(self, piece_id: str) -> Piece:
        """The piece with this id."""
        return next(p for p in self.pieces if p.id == piece_id)

    def ready(self, force: bool = False) -> list[Piece]:
        """Pieces to run now: not done (stale ones only when forced), hash known, every
        dependency done."""
        done = {p.id for p in self.pieces if p.state == DONE}
        states = (MISSING, RUNNING, STALE) if force else (MISSING, RUNNING)
        return [p for p in self.pieces if p.state in states and p.hash is not None
                and all(d in done for d in p.deps)]

    def stale(self) -> list[Piece]:
        """The pieces whose records differ from the plan."""
        return [p for p in self.pieces if p.state == STALE]

    def counts(self) -> dict[str, int]:
        """How many pieces are in each state."""
        return {state: sum(p.state == state for p in self.pieces)
                for state in (DONE, RUNNING, MISSING, STALE)}


def digest(data: Any) -> str:
    """sha256 of data as canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def make_plan(study: Study) -> Plan:
    """Every piece of the study with its hash and state (see the module docstring)."""
    root = study.data_root or data_root()
    env = {DATA_ROOT_ENV: str(study.data_root)} if study.data_root else {}
    pieces: list[Piece] = []
    for family in study.families:
        pieces += _family_pieces(study, family, root)
    runs = [p for p in pieces if p.kind == "train"]
    for run in runs:
        pieces += _eval_pieces(study, run)
    pieces.append(_report_piece(study, runs, [p for p in pieces if p.kind in ("eval", "sweep")]))
    plan = Plan(study, pieces, env)
    _assess(plan)
    return plan


def read_family_manifest(study: Study, family: Family) -> Manifest:
    """The family's manifest, parsed (its files are checked by the data piece)."""
    if not family.manifest.is_file():
        raise StudyError(study.path, f"datasets.{family.name}.manifest",
                         f"{family.manifest}: no such manifest file")
    return parse_manifest(read_manifest_text(family.manifest), family.manifest)


def _family_pieces(study: Study, family: Family, root: Path) -> list[Piece]:
    manifest = read_family_manifest(study, family)
    entries = family_entries(study, family, manifest)
    if not entries:
        raise StudyError(study.path, f"datasets.{family.name}.manifest",
                         f"{family.manifest} lists no datasets")
    producers = [_producer(study, family, entry, root) for entry in entries
                 if not isinstance(entry, DatasetEntry)]
    made = {p.extra["dataset"]: _made_entry(p) for p in producers}
    known = [e.to_dict() if isinstance(e, DatasetEntry) else made[e.id] for e in entries]
    datasets = None if any(e is None for e in known) else [_identity(e) for e in known]
    sections = study_sections(study, manifest)
    data = _data_piece(study, family, sections, known, datasets, [p.id for p in producers])
    pieces = [*producers, data]
    for method in study.methods:
        pieces += _train_pieces(study, family, method, sections, data, datasets, None)
    for name in study.references.methods:
        for i, entry in enumerate(entries):
            one = None if datasets is None else [datasets[i]]
            pieces += _train_pieces(study, family, study.method(name), sections, data, one,
                                    entry.id)
    return pieces


def family_entries(study: Study, family: Family,
                   manifest: Manifest) -> list[DatasetEntry | PendingEntry]:
    """The manifest's entries the family trains on: those `ids` names (in the manifest's
    order), or every entry; an id the manifest lacks is a `StudyError` naming it."""
    entries = manifest.ordered_entries()
    if family.ids is None:
        return entries
    listed = [e.id for e in entries]
    for i, dataset_id in enumerate(family.ids):
        if dataset_id not in listed:
            raise StudyError(study.path, f"datasets.{family.name}.ids[{i}]",
                             f"{dataset_id!r} is not in {family.manifest}; it lists "
                             f"{', '.join(listed)}")
    return [e for e in entries if e.id in family.ids]


def _identity(entry: dict[str, Any]) -> dict[str, Any]:
    """What a dataset contributes to a hash: its entry without the path (a moved file with the
    same content is the same input)."""
    return {k: v for k, v in entry.items() if k != "path"}


def _made_entry(producer: Piece) -> dict[str, Any] | None:
    """The manifest entry a collect or fetch piece recorded when it was done, if it is."""
    record = read_json(producer.records.done)
    if record is None or record.get("hash") != producer.hash:
        return None
    entry = (record.get("info") or {}).get("entry")
    return entry if isinstance(entry, dict) else None


def _producer(study: Study, family: Family, entry: Any, root: Path) -> Piece:
    """The collect (or, for a DSRL id, fetch) piece of a pending entry."""
    if entry.id in DSRL_RELEASES:
        folder = study.out / "datasets" / entry.id
        args = ["dataset", "fetch", entry.id, "--out", str(root), "--manifest",
                str(folder / "manifest.yaml")]
        return Piece("fetch", entry.id, RecordPaths(folder, "fetch"), {"name": entry.id}, {},
                     args=args, extra={"dataset": entry.id, "manifest": folder / "manifest.yaml"})
    if entry.id != f"{entry.robot}-{entry.task}":
        raise StudyError(family.manifest, entry.id, f"a pending dataset to collect has the id "
                         f"{entry.robot}-{entry.task} (the id `geodt collect` gives it); a "
                         "DSRL one is named as DSRL names it")
    settings = family.collect
    thresholds = settings.thresholds or list(DEFAULT_THRESHOLDS.get(entry.task, ()))
    out = root / "collect" / entry.id
    config = {"robot": entry.robot, "task": entry.task, "thresholds": thresholds,
              "steps": settings.steps, "seed": settings.seed, "seeds": settings.seeds,
              "envs": settings.envs, "n_steps": settings.n_steps, "warmup": settings.warmup,
              "grid_filter": settings.grid_filter, "lagrangian": settings.lagrangian}
    # Only a measure other than the default enters the hash, so pieces made before the setting
    # existed (all with the default) stay done.
    if settings.cost_measure != CollectSettings.cost_measure:
        config["cost_measure"] = settings.cost_measure
    args = ["collect", "--robot", entry.robot, "--task", entry.task, "--thresholds",
            ",".join(f"{t:g}" for t in thresholds), "--steps", str(settings.steps),
            "--seed", str(settings.seed), "--seeds", str(settings.seeds),
            "--envs", str(settings.envs), "--n-steps", str(settings.n_steps),
            "--warmup", f"{settings.warmup:g}", "--lagrangian", settings.lagrangian,
            "--cost-measure", settings.cost_measure,
            *([] if settings.grid_filter else ["--no-grid-filter"]),
            *(["--jobs", str(settings.jobs)] if settings.jobs else []),
            "--out", str(out), "--manifest", str(out / "manifest.yaml")]
    units = settings.steps * len(thresholds) * settings.seeds
    return Piece("collect", entry.id, RecordPaths(out, "collect"), config, {}, args=args,
                 units=units, extra={"dataset": entry.id, "manifest": out / "manifest.yaml"})


def manifest_paths(study: Study, family: Family) -> tuple[Path, Path]:
    """The family's working manifest, and the folder of its single-dataset manifests."""
    folder = study.out / "manifests"
    return folder / f"{family.name}.yaml", folder / family.name


def _data_piece(study: Study, family: Family, sections: dict[str, Any],
                entries: list[dict[str, Any] | None], datasets: list[dict[str, Any]] | None,
                deps: list[str]) -> Piece:
    whole, singles = manifest_paths(study, family)
    config = {"sections": sections, "references": bool(study.references.methods)}
    return Piece("data", family.name, RecordPaths(whole.parent, family.name), config,
                 None if datasets is None else {"datasets": datasets}, deps=deps,
                 units=len(entries), extra={"entries": entries, "sections": sections,
                                            "manifest": whole, "singles": singles,
                                            "references": bool(study.references.methods)})


def overrides(method: Method, seed: int) -> list[str]:
    """The `--set` values of one run: the method's own, its model and the seed."""
    return [*method.overrides, f"model.name={method.model}", f"train.seed={seed}"]


def study_sections(study: Study, manifest: Manifest) -> dict[str, Any]:
    """The sections of the manifests the study's runs train on: the family manifest's, with
    the study's `defaults` and then its `scale` written in."""
    from geodt.train.config import parse_overrides, resolve

    sections = dict(manifest.sections)
    try:
        resolve(sections, [])
    except GeodtError as exc:
        raise type(exc)(manifest.path, exc.key, exc.reason) from None
    for where, items in (("defaults", study.defaults), ("scale", study.scale)):
        try:
            sections = merged(sections, parse_overrides(items))
            resolve(sections, [])
        except GeodtError as exc:
            raise StudyError(study.path, where, f"{exc.key}: {exc.reason}") from None
    return sections


def merged(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """`base` with the nested settings of `extra` written over it."""
    out = dict(base)
    for key, value in extra.items():
        inner = out.get(key)
        out[key] = merged(inner, value) if isinstance(value, dict) and isinstance(inner, dict) \
            else value
    return out


def resolved_config(study: Study, method: Method, sections: dict[str, Any],
                    seed: int) -> dict[str, Any]:
    """The run's configuration as `geodt train` resolves it, or a `StudyError` naming the
    method (whose settings, with the defaults and the scale, do not resolve)."""
    from geodt.train.config import resolve

    try:
        return resolve(sections, overrides(method, seed)).to_dict()
    except GeodtError as exc:
        raise StudyError(study.path, f"methods.{method.name}",
                         f"{exc.key}: {exc.reason} (with the defaults and scale)") from None


def _train_pieces(study: Study, family: Family, method: Method, sections: dict[str, Any],
                  data: Piece, datasets: list[dict[str, Any]] | None,
                  single: str | None) -> list[Piece]:
    whole, singles = manifest_paths(study, family)
    train_manifest = whole if single is None else singles / f"{single}.yaml"
    base = study.out / family.name / method.name
    if single is not None:
        base = base / f"task={single}"
    seeds = method.seeds if method.seeds is not None else study.seeds
    if single is not None and study.references.seeds is not None:
        seeds = study.references.seeds
    pieces = []
    for seed in seeds:
        config = resolved_config(study, method, sections, seed)
        folder = base / f"seed={seed}"
        args = ["train", "--manifest", str(train_manifest),
                *(a for o in overrides(method, seed) for a in ("--set", o)),
                "--out", str(folder)]
        n_tasks = 1 if single is not None else len(data.extra["entries"])
        pieces.append(Piece(
            "train", str(folder.relative_to(study.out)), RecordPaths(folder, "train"),
            {"run": config}, None if datasets is None else {"datasets": datasets},
            deps=[data.id], args=args,
            units=config["train"]["steps"] * config["train"]["batch_size"],
            extra={"folder": folder, "method": method.name, "single": single,
                   "n_tasks": n_tasks}))
    return pieces


def _seed_args(seeds: list[int]) -> list[str]:
    return [a for s in seeds for a in ("--seed", str(s))]


def _eval_pieces(study: Study, run: Piece) -> list[Piece]:
    ev = study.evaluation
    folder: Path = run.extra["folder"]
    inputs = None if run.hash is None else {"train": run.hash}
    options = ["--episodes", str(ev.episodes), *_seed_args(ev.seeds), "--envs", str(ev.envs),
               "--checkpoint", ev.checkpoint,
               *(a for c in ev.target_costs for a in ("--target-cost", f"{c:g}")),
               *([] if ev.target_return is None else ["--target-return", f"{ev.target_return:g}"]),
               *ev.args]
    n = run.extra["n_tasks"] * len(ev.seeds) * ev.episodes * max(1, len(ev.target_costs))
    pieces = [Piece("eval", run.key, RecordPaths(folder / "eval", "eval"), {"args": options},
                    inputs, deps=[run.id], args=["eval", str(folder), *options], units=n)]
    sweep = ev.sweep
    methods = sweep.methods if sweep and sweep.methods is not None else \
        [m.name for m in study.methods]
    if sweep and run.extra["single"] is None and run.extra["method"] in methods:
        seeds = sweep.seeds if sweep.seeds is not None else ev.seeds
        options = ["--sweep-costs", sweep.costs, "--episodes", str(sweep.episodes),
                   *_seed_args(seeds), "--envs", str(sweep.envs), "--checkpoint", ev.checkpoint,
                   *sweep.args]
        n = run.extra["n_tasks"] * len(seeds) * sweep.episodes * int(sweep.costs.split(":")[2])
        pieces.append(Piece("sweep", run.key, RecordPaths(folder / "eval", "sweep"),
                            {"args": options}, inputs, deps=[run.id],
                            args=["eval", str(folder), *options], units=n))
    return pieces


def _report_piece(study: Study, runs: list[Piece], evaluations: list[Piece]) -> Piece:
    folder = study.out / "report"
    hashes = {p.id: p.hash for p in evaluations}
    inputs = None if any(h is None for h in hashes.values()) else hashes
    options = ["--out", str(folder), "--format", study.report.format,
               "--lam", f"{study.report.lam:g}", *(["--paper"] if study.report.paper else [])]
    args = ["report", *(str(r.extra["folder"]) for r in runs), *options]
    return Piece("report", "report", RecordPaths(folder, "report"),
                 {"options": options, "runs": [r.key for r in runs]}, inputs,
                 deps=[p.id for p in evaluations], args=args, units=len(runs))


# --- where each piece stands ---------------------------------------------------------------------


def _assess(plan: Plan) -> None:
    done: set[str] = set()
    for piece in plan.pieces:
        piece.state, piece.note = _state(piece)
        waiting = [d for d in piece.deps if d not in done]
        if piece.state == MISSING and waiting:
            kinds = dict.fromkeys(d.split(" ", 1)[0] for d in waiting)
            piece.note = f"after {len(waiting)} " if len(waiting) > 1 else "after "
            piece.note += ", ".join(kinds)
        if piece.state == DONE:
            done.add(piece.id)


def _state(piece: Piece) -> tuple[str, str]:
    if is_running(piece.records):
        return RUNNING, ""
    if piece.hash is None:
        return MISSING, ""
    marker = read_json(piece.records.done)
    if marker is not None:
        if marker.get("hash") != piece.hash:
            return STALE, f"made from other settings or inputs (hash {str(marker['hash'])[:8]})"
        if not outputs_intact(marker):
            return STALE, "its outputs changed since it was made"
        return DONE, ""
    attempt = read_json(piece.records.attempt)
    if attempt is not None and attempt.get("hash") != piece.hash:
        return STALE, "an unfinished attempt of other settings is there"
    if attempt is None and foreign_files(piece):
        return STALE, "its folder holds files no study recorded"
    if attempt is not None and attempt.get("exit") not in (None, 0):
        return MISSING, f"failed last time (exit {attempt['exit']}; {piece.records.log})"
    return MISSING, "resumes" if attempt is not None else ""


def record_names(piece: Piece) -> set[str]:
    """The names of the piece's own records in its folder."""
    r = piece.records
    return {p.name for p in (r.done, r.attempt, r.lock, r.log)}


def foreign_files(piece: Piece) -> bool:
    """Whether a collect or run folder already holds work (that would be resumed into)."""
    folder = piece.records.folder
    if piece.kind not in ("collect", "train") or not folder.is_dir():
        return False
    if piece.kind == "train":
        from geodt.train.trainer import RUN_FILES

        return any((folder / name).exists() for name in RUN_FILES)
    return any(name not in record_names(piece) for name in os.listdir(folder))
