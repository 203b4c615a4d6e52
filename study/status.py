"""Where a study stands: each piece's state and time, and an estimate of the time left.

The estimate divides each piece's amount of work (env steps to collect, samples to train on,
episodes to run) by the rate of that kind of piece: the rate of this study's finished pieces of
the kind when there are any, else a built-in rate. The built-in rates come from one `make demo`
(width-64 models, each piece a fresh process) on a 2-core machine that other jobs shared, so
they give an order of magnitude at best; they are replaced as soon as one piece of the kind is
done. A download (fetch) has no built-in rate: its time is left out until one is done.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from geodt.study.kinds import KINDS
from geodt.study.piece import DONE, RUNNING, Piece
from geodt.study.plan import Plan
from geodt.study.records import read_json

# Work units per second of each kind (see the module docstring), from the table of kinds:
# collect env steps, train samples (steps x batch size), eval and sweep episodes, data
# datasets, report runs.
BUILT_IN_RATES: dict[str, float] = {
    kind.name: kind.rate for kind in KINDS.values() if kind.rate is not None}


@dataclass
class StatusRow:
    """A piece, the seconds it took (done) or has run (running), and the seconds left."""

    piece: Piece
    seconds: float | None
    left: float | None


@dataclass
class Status:
    """Every piece's row, the count of each state and the seconds left."""

    rows: list[StatusRow]
    counts: dict[str, int]
    left: float
    measured: list[str]  # kinds whose rate comes from this study's finished pieces
    unknown: int = 0  # pieces not done with no estimate (downloads)


def study_rates(plan: Plan) -> tuple[dict[str, float], list[str]]:
    """Units per second per kind, from the done markers made in one attempt (a resumed piece
    records the time of its last attempt only), else built in."""
    units: dict[str, float] = {}
    seconds: dict[str, float] = {}
    for piece in plan.pieces:
        marker = read_json(piece.records.done) if piece.state == DONE else None
        if marker and marker.get("seconds", 0) > 0 and marker.get("attempts", 1) == 1:
            units[piece.kind] = units.get(piece.kind, 0.0) + float(marker.get("units", 1))
            seconds[piece.kind] = seconds.get(piece.kind, 0.0) + float(marker["seconds"])
    rates = dict(BUILT_IN_RATES)
    rates.update({kind: units[kind] / seconds[kind] for kind in units})
    return rates, sorted(units)


def study_status(plan: Plan, now: float | None = None) -> Status:
    """Each piece's row and the estimated seconds left for the pieces not done."""
    now = time.time() if now is None else now
    rates, measured = study_rates(plan)
    rows = []
    for piece in plan.pieces:
        rate = rates.get(piece.kind)
        estimate = None if rate is None else piece.units / rate
        if piece.state == DONE:
            marker = read_json(piece.records.done) or {}
            rows.append(StatusRow(piece, marker.get("seconds"), 0.0))
        elif piece.state == RUNNING:
            attempt = read_json(piece.records.attempt) or {}
            elapsed = now - attempt.get("started", now)
            rows.append(StatusRow(piece, elapsed, None if estimate is None
                                  else max(0.0, estimate - elapsed)))
        else:
            rows.append(StatusRow(piece, None, estimate))
    unknown = sum(r.left is None for r in rows)
    return Status(rows, plan.counts(), sum(r.left or 0.0 for r in rows), measured, unknown)


def duration(seconds: float | None) -> str:
    """`42 s`, `3.5 min`, `2.1 h`; `-` for none."""
    if seconds is None:
        return "-"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def summary_line(status: Status) -> str:
    """`5 done, 1 running, 11 missing, 0 stale; about 4.2 min left (rates of ...)`."""
    counts = ", ".join(f"{n} {state}" for state, n in status.counts.items())
    if status.left <= 0 and not status.unknown:
        return f"{counts}; nothing left to make"
    kinds = {row.piece.kind for row in status.rows if row.left}
    source = "built-in rates" if not status.measured else \
        "rates of the pieces done" if kinds <= set(status.measured) else \
        "rates of the pieces done, built-in ones for the other kinds"
    unknown = f", and {status.unknown} download(s)" if status.unknown else ""
    return f"{counts}; about {duration(status.left)} left{unknown} ({source})"
