"""The builders of a study's pieces, one per kind (the table in study/kinds.py names them):
each turns the study's settings into pieces with their configuration, inputs and command.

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
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from geodt.collect.config import CollectConfig, command_args, recorded_settings
from geodt.core.errors import GeodtError
from geodt.core.names import snapshot_step
from geodt.core.parsing import parse_lo_hi_n
from geodt.dataset.envs import DSRL_RELEASES
from geodt.dataset.manifest import (
    DatasetEntry,
    Manifest,
    PendingEntry,
    parse_manifest,
    read_manifest_text,
)
from geodt.study.piece import Piece
from geodt.study.records import RecordPaths, read_json
from geodt.study.spec import Family, Method, Study, StudyError


def read_family_manifest(study: Study, family: Family) -> Manifest:
    """The family's manifest, parsed (its files are checked by the data piece)."""
    if not family.manifest.is_file():
        raise StudyError(study.path, f"datasets.{family.name}.manifest",
                         f"{family.manifest}: no such manifest file")
    return parse_manifest(read_manifest_text(family.manifest), family.manifest)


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


def identity(entry: dict[str, Any]) -> dict[str, Any]:
    """What a dataset contributes to a hash: its entry without the path (a moved file with the
    same content is the same input)."""
    return {k: v for k, v in entry.items() if k != "path"}


def made_entry(producer: Piece) -> dict[str, Any] | None:
    """The manifest entry a collect or fetch piece recorded when it was done, if it is."""
    record = read_json(producer.records.done)
    if record is None or record.get("hash") != producer.hash:
        return None
    entry = (record.get("info") or {}).get("entry")
    return entry if isinstance(entry, dict) else None


def makes_fetch(entry: DatasetEntry | PendingEntry) -> bool:
    """Whether a pending dataset is fetched: a DSRL release, named as DSRL names it."""
    return entry.id in DSRL_RELEASES


def makes_collect(entry: DatasetEntry | PendingEntry) -> bool:
    """Whether a pending dataset is collected: any that is not a DSRL release."""
    return not makes_fetch(entry)


def build_fetch(study: Study, family: Family, entry: PendingEntry, root: Path) -> Piece:
    """The fetch piece of a pending DSRL dataset."""
    folder = study.out / "datasets" / entry.id
    args = ["dataset", "fetch", entry.id, "--out", str(root), "--manifest",
            str(folder / "manifest.yaml")]
    return Piece("fetch", entry.id, RecordPaths(folder, "fetch"), {"name": entry.id}, {},
                 args=args, extra={"dataset": entry.id, "manifest": folder / "manifest.yaml"})


def build_collect(study: Study, family: Family, entry: PendingEntry, root: Path) -> Piece:
    """The collect piece of a pending dataset: `geodt collect` with the family's settings; its
    hash and its command are the same `recorded_settings`."""
    if entry.id != f"{entry.robot}-{entry.task}":
        raise StudyError(family.manifest, entry.id, f"a pending dataset to collect has the id "
                         f"{entry.robot}-{entry.task} (the id `geodt collect` gives it); a "
                         "DSRL one is named as DSRL names it")
    out = root / "collect" / entry.id
    config = CollectConfig(entry.robot, entry.task, family.collect, out, out / "manifest.yaml")
    units = config.settings.steps * config.settings.runs(entry.task)
    return Piece("collect", entry.id, RecordPaths(out, "collect"), recorded_settings(config),
                 {}, args=["collect", *command_args(config)], units=units,
                 extra={"dataset": entry.id, "manifest": out / "manifest.yaml"})


def manifest_paths(study: Study, family: Family) -> tuple[Path, Path]:
    """The family's working manifest, and the folder of its single-dataset manifests."""
    folder = study.out / "manifests"
    return folder / f"{family.name}.yaml", folder / family.name


def build_data(study: Study, family: Family, sections: dict[str, Any],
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


def build_train(study: Study, family: Family, method: Method, sections: dict[str, Any],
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


def build_eval(study: Study, run: Piece) -> list[Piece]:
    """The evaluation of a trained run (`geodt eval`) at `evaluation.checkpoint`, in its
    `eval/` folder, and at each of `evaluation.checkpoints` in `eval-step-N/` (its piece's key
    `<run>@step-N`, `extra["snapshot"]` the name)."""
    ev = study.evaluation
    folder: Path = run.extra["folder"]
    shared = ["--episodes", str(ev.episodes), *_seed_args(ev.seeds), "--envs", str(ev.envs)]
    targets = [*(a for c in ev.target_costs for a in ("--target-cost", f"{c:g}")),
               *([] if ev.target_return is None else ["--target-return", _number_or_name(
                   ev.target_return)]),
               *ev.args]
    n = run.extra["n_tasks"] * len(ev.seeds) * ev.episodes * max(1, len(ev.target_costs))
    check_snapshots(study, run)

    def piece(checkpoint: str, snapshot: bool) -> Piece:
        options = [*shared, "--checkpoint", checkpoint, *targets]
        where = folder / (f"eval-{checkpoint}" if snapshot else "eval")
        # the folder is not hashed: a study moved elsewhere keeps its evaluations
        out = ["--out", str(where)] if snapshot else []
        return Piece("eval", f"{run.key}@{checkpoint}" if snapshot else run.key,
                     RecordPaths(where, "eval"), {"args": options}, _run_input(run),
                     deps=[run.id], args=["eval", str(folder), *options, *out], units=n,
                     extra={"snapshot": checkpoint} if snapshot else {})

    return [piece(ev.checkpoint, False), *(piece(name, True) for name in ev.checkpoints)]


def check_snapshots(study: Study, run: Piece) -> None:
    """Each snapshot `evaluation.checkpoints` names is one the run will keep: a multiple of its
    `train.snapshot_every` within its steps, and before its last step when the main evaluation
    is of `last` (that point would be there twice)."""
    train = run.config["run"]["train"]
    every, steps = train.get("snapshot_every", 0), train["steps"]
    last = study.evaluation.checkpoint == "last"
    for name in study.evaluation.checkpoints:
        step = snapshot_step(name) or 0  # a step-N name: `Evaluation.checks` saw to it
        if not every or step % every or step > steps or (last and step == steps):
            why = ("it keeps none: train.snapshot_every is 0" if not every else
                   f"it keeps step-N for N a multiple of {every} up to {steps}"
                   + (f"; step-{steps} is `last`, evaluated already" if last else ""))
            raise StudyError(study.path, "evaluation.checkpoints", f"{name}: run {run.key} "
                             f"has no such snapshot ({why})")


def build_sweep(study: Study, run: Piece) -> list[Piece]:
    """The zero-shot budget sweep of a multi-task run of a sweep method (none otherwise)."""
    ev = study.evaluation
    sweep = ev.sweep
    methods = sweep.methods if sweep and sweep.methods is not None else \
        [m.name for m in study.methods]
    if not sweep or run.extra["single"] is not None or run.extra["method"] not in methods:
        return []
    folder: Path = run.extra["folder"]
    seeds = sweep.seeds if sweep.seeds is not None else ev.seeds
    options = ["--sweep-costs", sweep.costs, "--episodes", str(sweep.episodes),
               *_seed_args(seeds), "--envs", str(sweep.envs), "--checkpoint", ev.checkpoint,
               *sweep.args]
    _, _, budgets = parse_lo_hi_n(sweep.costs)
    n = run.extra["n_tasks"] * len(seeds) * sweep.episodes * budgets
    return [Piece("sweep", run.key, RecordPaths(folder / "eval", "sweep"), {"args": options},
                  _run_input(run), deps=[run.id], args=["eval", str(folder), *options],
                  units=n)]


def _run_input(run: Piece) -> dict[str, Any] | None:
    """What an evaluation hashes of its run: the run's hash (None while it is open)."""
    return None if run.hash is None else {"train": run.hash}


def build_report(study: Study, runs: list[Piece], evaluations: list[Piece]) -> Piece:
    folder = study.out / "report"
    hashes = {p.id: p.hash for p in evaluations}
    inputs = None if any(h is None for h in hashes.values()) else hashes
    options = ["--out", str(folder), "--format", study.report.format,
               "--lam", f"{study.report.lam:g}", *(["--paper"] if study.report.paper else [])]
    # A run folder stands for its main evaluation; snapshot evaluations are named by file.
    snapshots = [str(p.records.folder / "eval.json") for p in evaluations
                 if p.extra.get("snapshot")]
    args = ["report", *(str(r.extra["folder"]) for r in runs), *snapshots, *options]
    return Piece("report", "report", RecordPaths(folder, "report"),
                 {"options": options, "runs": [r.key for r in runs]}, inputs,
                 deps=[p.id for p in evaluations], args=args, units=len(runs))


def _number_or_name(value: float | str) -> str:
    """A target return as `geodt eval` reads it: a name as itself, a number as `:g`."""
    return value if isinstance(value, str) else f"{value:g}"
