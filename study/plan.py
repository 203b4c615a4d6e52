"""The plan of a study: every piece, the hash of what makes it, and where it stands.

`make_plan` lists the pieces in the order they can run: for each family its producers (collect,
fetch), its data piece and its training runs, then each run's evaluations, then the report. The
kinds, their builders (study/build.py) and what each makes are in the table of study/kinds.py.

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

from dataclasses import dataclass
from pathlib import Path

from geodt.dataset.manifest import DatasetEntry
from geodt.dataset.root import DATA_ROOT_ENV, data_root
from geodt.study.build import (
    family_entries,
    identity,
    made_entry,
    read_family_manifest,
    study_sections,
)
from geodt.study.kinds import KINDS, PER_RUN, kind_of, producer_for
from geodt.study.piece import DONE, MISSING, RUNNING, STALE, Piece
from geodt.study.records import is_running, outputs_intact, read_json
from geodt.study.spec import Family, Study, StudyError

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
    pieces: list[Piece] = []
    for family in study.families:
        pieces += _family_pieces(study, family, root)
    runs = [p for p in pieces if kind_of(p).evaluated]
    for run in runs:
        for kind in PER_RUN:
            pieces += kind.build(study, run)
    evaluations = [p for p in pieces if kind_of(p).reported]
    pieces.append(KINDS["report"].build(study, runs, evaluations))
    refuse_outside(pieces, [study.out, root])
    plan = Plan(study, pieces, env)
    _assess(plan)
    return plan


def _family_pieces(study: Study, family: Family, root: Path) -> list[Piece]:
    manifest = read_family_manifest(study, family)
    entries = family_entries(study, family, manifest)
    if not entries:
        raise StudyError(study.path, f"datasets.{family.name}.manifest",
                         f"{family.manifest} lists no datasets")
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
    resolved; checked before anything is cleared or written."""
    resolved = [home.resolve() for home in homes]
    for piece in pieces:
        folder = piece.records.folder.resolve()
        if not any(folder.is_relative_to(home) for home in resolved):
            raise StudyError(piece.records.folder, piece.id, f"resolves to {folder}, outside "
                             f"the study's folders {', '.join(map(str, resolved))}")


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


def foreign_files(piece: Piece) -> bool:
    """Whether a collect or run folder already holds work (that would be resumed into)."""
    return piece.records.folder.is_dir() and kind_of(piece).has_work(piece)
