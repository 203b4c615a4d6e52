"""The data piece of a family: check its datasets and write the manifests the runs train on.

Every dataset (pinned in the family's manifest, or made by a collect or fetch piece) must have
its recorded size, byte hash and content hash, and pass validation without an error. The piece
then writes `<out>/manifests/<family>.yaml` (the family's sections and every dataset, in the
manifest's order) and, when the study has single-task references, one manifest per dataset
under `<out>/manifests/<family>/`, and prints the Table 4 statistics.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from geodt.dataset.manifest import DatasetEntry, Manifest, save_manifest, verify_entry
from geodt.dataset.stats import compute_stats, render
from geodt.dataset.validate import validate_file
from geodt.study.piece import Piece
from geodt.study.spec import StudyError


def make_data(piece: Piece, say: Callable[[str], None]) -> None:
    """Check the family's datasets and write its manifests; `say` gets each line of text."""
    entries = [DatasetEntry(**entry) for entry in piece.extra["entries"]]
    for entry in entries:
        check_dataset(entry, say)
    sections: dict[str, Any] = piece.extra["sections"]
    whole = Path(piece.extra["manifest"])
    write_manifest(whole, entries, sections)
    say(f"wrote {whole} ({len(entries)} datasets)")
    if piece.extra["references"]:
        for entry in entries:
            single = Path(piece.extra["singles"]) / f"{entry.id}.yaml"
            write_manifest(single, [entry], sections)
            say(f"wrote {single}")
    rows = compute_stats([e.resolved_path() for e in entries])
    say("Dataset statistics (Table 4 layout)\n" + render(rows, "markdown"))


def check_dataset(entry: DatasetEntry, say: Callable[[str], None]) -> None:
    """Hashes as recorded, and no validation error (the first one is raised)."""
    path = entry.resolved_path()
    if not path.exists():
        raise StudyError(path, f"{entry.id}.path", "no such dataset file")
    verify_entry(entry)
    report = validate_file(path)
    if report.errors:
        first = report.errors[0]
        raise StudyError(path, first.key, f"{first.check}: {first.message}")
    say(f"{entry.id}: {path} ok ({report.format}, {report.n_episodes} episodes, "
        f"{report.n_transitions} steps, {len(report.warnings)} warnings, content hash "
        f"{entry.content_hash[:16]}...)")


def write_manifest(path: Path, entries: list[DatasetEntry], sections: dict[str, Any]) -> None:
    """A training manifest with these datasets and sections, written atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    save_manifest(Manifest(path, entries, dict(sections), order=[e.id for e in entries]))
