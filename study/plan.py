"""The plan of a study: every piece, the hash of what makes it, and where it stands.

`make_plan` lists the pieces in the order they can run: for each family its producers (collect,
fetch), its data piece and its training runs, then each run's evaluations, then the report. The
kinds, their builders (study/build.py) and what each makes are in the table of study/kinds.py.

A piece's hash is the sha256 of its kind, its resolved configuration and its inputs: a
dataset's entry (content hash, counts, kappa, reward range) for data and training, the hash of
the run for its evaluations, those of every evaluation for the report. An input that does not
exist yet (a dataset still to collect) leaves the hash open and the piece waiting.

A piece is done when its done marker holds the plan's hash, its outputs are there with their
recorded sizes and sha256 content hashes, and every piece it needs is done and is what it was
when the piece was made (`made_digest`: not made again since, its outputs unchanged). A marker
with another hash, changed outputs, a dependency made again, changed or not done (so a change
makes every piece after it stale, the report included), a marker without content hashes (an
earlier version's), an unfinished attempt of another configuration, or a collect or run folder
that holds files no study recorded makes the piece stale: `study run` refuses it unless
`--force`.

Before any piece is built the plan's size is bounded (MAX_PIECES, study/spec.py), and before
any is assessed every piece's records must fit the file system and stay in the study's folders.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from geodt.core.atomic import check_folder_path, check_name_lengths
from geodt.core.errors import GeodtError
from geodt.dataset.manifest import DatasetEntry, Manifest, PendingEntry
from geodt.dataset.root import DATA_ROOT_ENV, data_root
from geodt.study.build import (
    family_entries,
    identity,
    made_entry,
    read_family_manifest,
    study_sections,
)
from geodt.study.kinds import KINDS, PER_RUN, kind_of, producer_for
from geodt.study.piece import (
    DONE,
    MISSING,
    RUNNING,
    STALE,
    Piece,
    made_digest,
    marker_problem,
    real_folder,
)
from geodt.study.records import is_running, read_json
from geodt.study.spec import MAX_PIECES, Family, Method, Study, StudyError

__all__ = ["Plan", "make_plan", "refuse_outside"]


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


def make_plan(study: Study) -> Plan:
    """Every piece of the study with its hash and state (see the module docstring)."""
    root = study.data_root or data_root()
    env = {DATA_ROOT_ENV: str(study.data_root)} if study.data_root else {}
    families = [_read_family(study, family) for family in study.families]
    refuse_too_many(study, [entries for _, _, entries in families])
    pieces: list[Piece] = []
    for family, manifest, entries in families:
        pieces += _family_pieces(study, family, manifest, entries, root)
    runs = [p for p in pieces if kind_of(p).evaluated]
    for run in runs:
        for kind in PER_RUN:
            pieces += kind.build(study, run)
    evaluations = [p for p in pieces if kind_of(p).reported]
    pieces.append(KINDS["report"].build(study, runs, evaluations))
    refuse_unwritable(study, pieces)
    refuse_outside(pieces, [study.out, root])
    plan = Plan(study, pieces, env)
    _assess(plan)
    return plan


Entries = list[DatasetEntry | PendingEntry]


def _read_family(study: Study, family: Family) -> tuple[Family, Manifest, Entries]:
    manifest = read_family_manifest(study, family)
    entries = family_entries(study, family, manifest)
    if not entries:
        raise StudyError(study.path, f"datasets.{family.name}.manifest",
                         f"{family.manifest} lists no datasets")
    return family, manifest, entries


def planned_pieces(study: Study, families: list[Entries]) -> tuple[int, int, int]:
    """How many pieces the plan holds, and of them the multi-task and single-task runs, from the
    study and the entries of each family (before any piece is built)."""
    def seeds(method: Method, single: bool) -> int:
        chosen = study.references.seeds if single and study.references.seeds is not None \
            else method.seeds if method.seeds is not None else study.seeds
        return len(chosen)

    sweep = study.evaluation.sweep
    swept = [] if sweep is None else sweep.methods if sweep.methods is not None else \
        [m.name for m in study.methods]
    multi = sum(seeds(m, False) for m in study.methods)
    singles = [sum(seeds(study.method(name), True) for name in study.references.methods)
               * len(entries) for entries in families]
    pending = sum(not isinstance(e, DatasetEntry) for entries in families for e in entries)
    sweeps = sum(seeds(study.method(name), False) for name in swept)
    runs = multi * len(families) + sum(singles)
    evaluations = 1 + len(study.evaluation.checkpoints)  # per run
    pieces = pending + len(families) + (1 + evaluations) * runs + sweeps * len(families) + 1
    return pieces, multi * len(families), sum(singles)


def refuse_too_many(study: Study, families: list[Entries]) -> None:
    """Refuse a plan of more than MAX_PIECES pieces before building any."""
    pieces, multi, singles = planned_pieces(study, families)
    if pieces > MAX_PIECES:
        key = "references" if singles > multi else "methods"
        raise StudyError(study.path, key, f"the plan would hold {pieces} pieces ({multi} "
                         f"multi-task and {singles} single-task runs, their evaluations and "
                         f"sweeps); expected at most {MAX_PIECES} (fewer methods, seeds, "
                         "references or datasets)")


def refuse_unwritable(study: Study, pieces: list[Piece]) -> None:
    """Refuse, before anything runs, a piece whose records the file system cannot hold: a name
    or a path too long, or a file where its folder or a parent of it would be."""
    for piece in pieces:
        try:
            check_name_lengths(piece.records.attempt, error=StudyError)
            check_folder_path(piece.records.folder)
        except GeodtError as exc:
            where = f"{exc.path} " if exc.path else ""
            raise StudyError(study.path, piece.id, f"its records: {where}{exc.reason}") from None


def _family_pieces(study: Study, family: Family, manifest: Manifest, entries: Entries,
                   root: Path) -> list[Piece]:
    producers = [producer_for(entry).build(study, family, entry, root) for entry in entries
                 if not isinstance(entry, DatasetEntry)]
    made = {p.extra["dataset"]: made_entry(p) for p in producers}
    known = [e.to_dict() if isinstance(e, DatasetEntry) else made[e.id] for e in entries]
    present = [e for e in known if e is not None]
    datasets = [identity(e) for e in present] if len(present) == len(known) else None
    sections = study_sections(study, manifest)
    data = KINDS["data"].build(study, family, sections, known, datasets,
                               [p.id for p in producers])
    train = KINDS["train"].build
    pieces = [*producers, data]
    for method in study.methods:
        pieces += train(study, family, method, sections, data, datasets, None)
    for name in study.references.methods:
        for i, entry in enumerate(entries):
            one = None if datasets is None else [datasets[i]]
            pieces += train(study, family, study.method(name), sections, data, one, entry.id)
    return pieces


def refuse_outside(pieces: list[Piece], homes: list[Path]) -> None:
    """Refuse a plan whose pieces keep records (and so clear, lock and write) in a folder that
    is not inside one of `homes` (the study's out folder, its data root) once symlinks are
    resolved; checked before anything is cleared or written. Each piece keeps the resolved
    homes, against which its folder is checked again when it runs (`real_folder`)."""
    resolved = tuple(home.resolve() for home in homes)
    for piece in pieces:
        piece.homes = resolved
        real_folder(piece)


# --- where each piece stands ---------------------------------------------------------------------


def _assess(plan: Plan) -> None:
    """Each piece's state in running order: a piece's dependencies come before it, so what
    each one made (`made_digest`, None when it is not done) is known when the piece is."""
    made: dict[str, str] = {}
    for piece in plan.pieces:
        piece.made_from = {d: made.get(d) for d in piece.deps}
        piece.state, piece.note = _state(piece)
        waiting = [d for d in piece.deps if d not in made]
        if piece.state == MISSING and waiting:
            kinds = dict.fromkeys(d.split(" ", 1)[0] for d in waiting)
            piece.note = f"after {len(waiting)} " if len(waiting) > 1 else "after "
            piece.note += ", ".join(kinds)
        marker = read_json(piece.records.done) if piece.state == DONE else None
        if marker is not None:
            made[piece.id] = made_digest(marker)


def _state(piece: Piece) -> tuple[str, str]:
    if is_running(piece.records):
        return RUNNING, ""
    if piece.hash is None:
        return MISSING, ""
    marker = read_json(piece.records.done)
    if marker is not None:
        problem = marker_problem(piece, marker)
        return (STALE, problem) if problem else (DONE, "")
    attempt = read_json(piece.records.attempt)
    if attempt is not None and attempt.get("hash") != piece.hash:
        return STALE, "an unfinished attempt of other settings is there"
    if attempt is None and foreign_files(piece):
        return STALE, "its folder holds files no study recorded"
    if attempt is not None and attempt.get("exit") not in (None, 0):
        return MISSING, f"failed last time (exit {attempt['exit']}; {piece.records.log})"
    return MISSING, "resumes" if attempt is not None else ""


def foreign_files(piece: Piece) -> bool:
    """Whether a collect or run folder already holds work (that would be resumed into)."""
    return piece.records.folder.is_dir() and kind_of(piece).has_work(piece)
