"""The report before rendering: its sections (tables, figures, notes) and its figures' data."""

from __future__ import annotations

from dataclasses import dataclass, field

from geodt.evaluate import metrics
from geodt.report.curves import CurvePoint
from geodt.report.load import SweepCurve
from geodt.report.scores import ScoreKey
from geodt.report.tables import Table


@dataclass
class Section:
    """A titled part of the report: tables, then figures, then notes."""

    title: str
    tables: list[Table] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    figures: list[tuple[str, str]] = field(default_factory=list)  # (file name, caption)


@dataclass
class Report:
    """Everything `geodt report` writes, before rendering."""

    lam: float
    sections: list[Section]
    scaling: dict[ScoreKey, dict[int, tuple[float | None, float]]]
    sweeps: dict[ScoreKey, tuple[int, list[metrics.LambdaPoint]]]
    curves: list[SweepCurve] = field(default_factory=list)
    learning: list[CurvePoint] = field(default_factory=list)  # runs evaluated along training
