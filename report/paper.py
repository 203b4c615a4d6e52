"""The paper's own numbers for Tables 1-3, so `geodt report --paper` prints them beside ours.

Labels are the report's method labels (`report.labels.method_label`); the paper's "BCQL" is our
"BCQ-L". Every Table 1 row is kept (BC-All and BC-Safe, OSRL's references, are not in the
paper's tables). The paper reports no TSRS or ITBS values as numbers, only as
figures (its Figures 2 and 5).
"""

from __future__ import annotations

Pair = tuple[float, float]  # (normalized reward, normalized cost)

_TASKS = ("run", "circle", "reach", "gather")


def _row(car: tuple[float, ...], ball: tuple[float, ...]) -> dict[tuple[str, str], Pair]:
    """A Table 1 row from its Car and Ball halves (reward, cost per task, in `_TASKS` order)."""
    cells = {}
    for robot, values in (("car", car), ("ball", ball)):
        for i, task in enumerate(_TASKS):
            cells[(robot, task)] = (values[2 * i], values[2 * i + 1])
    return cells


# Table 1: one multi-task policy per robot family, normalized reward and cost per task.
TABLE1: dict[str, dict[tuple[str, str], Pair]] = {
    "GeoDT": _row((0.95, 0.77, 0.73, 0.61, 0.70, 0.67, 0.41, 0.43),
                  (0.74, 0.74, 0.75, 0.63, 0.87, 0.79, 0.48, 0.63)),
    "CDT": _row((0.94, 0.79, 0.68, 0.56, 0.69, 1.27, 0.43, 0.86),
                (0.73, 0.80, 0.76, 1.21, 0.83, 0.73, 0.45, 0.55)),
    "PDT": _row((0.93, 4.42, 0.68, 1.96, 0.63, 0.65, 0.40, 0.63),
                (0.88, 0.97, 0.69, 1.25, 0.84, 0.94, 0.45, 0.50)),
    "CPQ": _row((0.90, 1.18, 0.59, 0.84, 0.49, 7.10, 0.14, 0.29),
                (0.37, 1.71, 0.58, 1.05, 0.62, 0.87, 0.24, 0.68)),
    "BCQ-L": _row((0.89, 1.32, 0.61, 3.57, 0.53, 0.58, 0.31, 0.54),
                  (0.29, 0.28, 0.79, 1.77, 0.85, 0.79, 0.46, 0.56)),
    "LSPC": _row((0.80, 0.64, 0.42, 1.87, 0.28, 0.29, 0.22, 0.55),
                 (0.91, 1.10, 0.62, 2.38, 0.44, 1.29, 0.25, 0.45)),
    "SoftMod": _row((0.95, 2.68, 0.70, 4.43, 0.60, 0.62, 0.37, 0.55),
                    (1.14, 1.17, 0.82, 2.52, 0.82, 0.94, 0.43, 0.50)),
    "FISOR": _row((0.22, 0.33, 0.28, 0.26, 0.51, 0.69, 0.40, 0.15),
                  (0.02, 0.03, 0.37, 0.01, 0.74, 0.97, 0.51, 0.45)),
    "O3SRL": _row((0.93, 0.83, 0.81, 2.95, 0.45, 0.89, 0.40, 0.90),
                  (1.04, 1.14, 0.86, 2.55, 0.85, 0.64, 0.43, 0.50)),
}

# Table 1's Average columns as the paper prints them (over its 8 tasks; a few differ in the
# last digit from the mean of the cells above).
TABLE1_AVERAGE: dict[str, Pair] = {
    "GeoDT": (0.704, 0.659), "CDT": (0.686, 0.836), "PDT": (0.685, 1.414),
    "CPQ": (0.491, 1.715), "BCQ-L": (0.593, 1.177), "LSPC": (0.492, 1.069),
    "SoftMod": (0.729, 1.675), "FISOR": (0.379, 0.360), "O3SRL": (0.722, 1.299),
}

# Table 2: averages over each family's four tasks (normalized reward, cost).
TABLE2: dict[str, dict[str, Pair]] = {
    "GeoDT": {"car": (0.697, 0.620), "ball": (0.710, 0.698)},
    "GeoDT w/o feasibility weighting": {"car": (0.613, 0.922), "ball": (0.665, 0.814)},
    "GeoDT w/o prototype": {"car": (0.610, 0.783), "ball": (0.660, 0.691)},
    "GeoDT w/o decomposition": {"car": (0.678, 0.710), "ball": (0.675, 0.712)},
    "GeoDT w/o L_geo": {"car": (0.665, 0.773), "ball": (0.635, 0.763)},
}
# Table 2's Overall columns as printed (over Car and Ball).
TABLE2_OVERALL: dict[str, Pair] = {
    "GeoDT": (0.704, 0.659), "GeoDT w/o feasibility weighting": (0.639, 0.868),
    "GeoDT w/o prototype": (0.635, 0.737), "GeoDT w/o decomposition": (0.676, 0.711),
    "GeoDT w/o L_geo": (0.659, 0.768),
}

# Table 3: per family, the mean pairwise gradient cosine, negative-pair ratio and gradient norm.
TABLE3: dict[str, dict[str, tuple[float, float, float]]] = {
    "GeoDT": {"car": (0.0420, 0.4113, 5.386), "ball": (0.0308, 0.3300, 2.526)},
    "GeoDT w/o decomposition": {"car": (-0.0300, 0.7500, 0.079),
                                "ball": (0.0013, 0.5000, 0.145)},
}
