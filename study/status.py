"""Where a study stands: each piece's state and time, and an estimate of the time left.

A piece's estimate is its kind's start-up time (`overhead`: a process starting, its imports,
its data read) plus its amount of work (env steps to collect, samples to train on, episodes to
run) divided by the rate of that kind: the rate of this study's finished pieces of the kind when
there are any (their units over their seconds past the start-up), else a built-in rate. The
built-in rates are the Car study's (docs/results.md, 2026-12-21, a 2-core machine, one piece a
core): a width-64 multi-task Transformer trained 192k samples in 160-200 s, an evaluation ran
60 episodes in 50-70 s and a sweep 80 in about 90 s, a Car collection of 4 runs x 1M steps took
75 min (Ball's envs are about 4x faster); they are replaced as soon as one piece of the kind is
done. The time left is the sum over pieces, one at a time: `--jobs N` shortens it by up to N. A
download (fetch) has no built-in rate: its time is left out until one is done.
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
            seconds[piece.kind] = seconds.get(piece.kind, 0.0) + working_seconds(
                piece.kind, float(marker["seconds"]))
    rates = dict(BUILT_IN_RATES)
    rates.update({kind: units[kind] / seconds[kind] for kind in units})
    return rates, sorted(units)


def working_seconds(kind: str, seconds: float) -> float:
    """A piece's seconds past its kind's start-up (at least a tenth of them)."""
    return max(seconds - KINDS[kind].overhead, 0.1 * seconds)


def estimate(piece: Piece, rates: dict[str, float]) -> float | None:
    """Seconds the piece takes: its kind's start-up and its units at the kind's rate."""
    rate = rates.get(piece.kind)
    return None if rate is None else KINDS[piece.kind].overhead + piece.units / rate


def study_status(plan: Plan, now: float | None = None) -> Status:
    """Each piece's row and the estimated seconds left for the pieces not done."""
    now = time.time() if now is None else now
    rates, measured = study_rates(plan)
    rows = []
    for piece in plan.pieces:
        expected = estimate(piece, rates)
        if piece.state == DONE:
            marker = read_json(piece.records.done) or {}
            rows.append(StatusRow(piece, marker.get("seconds"), 0.0))
        elif piece.state == RUNNING:
            attempt = read_json(piece.records.attempt) or {}
            elapsed = now - attempt.get("started", now)
            rows.append(StatusRow(piece, elapsed, None if expected is None
                                  else max(0.0, expected - elapsed)))
        else:
            rows.append(StatusRow(piece, None, expected))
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
    return (f"{counts}; about {duration(status.left)} left{unknown}, one piece at a time "
            f"({source})")
