"""Method labels of the report ("GeoDT", "CDT", "GeoDT w/o prototype", ...) and their order."""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from geodt.dataset.envs import ROBOTS
from geodt.train.models import MODELS as REGISTRY
from geodt.train.models.geodt import GeoDTConfig

# M of the paper, as GeoDTConfig sets it (the one place it is written down).
DEFAULT_PROTOTYPES = {f.name: f.default for f in fields(GeoDTConfig)}["prototypes"]
# (GeoDTConfig field, ablated when, label part), in the paper's Table 2 order. A missing field
# has GeoDTConfig's default, which is never the ablated value.
ABLATIONS: tuple[tuple[str, Any, str], ...] = (
    ("feasibility_weighting", lambda v: not v, "w/o feasibility weighting"),
    ("prototypes", lambda v: v == 0, "w/o prototype"),
    ("decomposition", lambda v: not v, "w/o decomposition"),
    ("lambda_geo", lambda v: v == 0, "w/o L_geo"),
    ("lambda_bal", lambda v: v > 0, "+ balancing loss"),
)


def ablations(model_settings: dict[str, Any]) -> list[str]:
    """The Table 2 label parts of a GeoDT run's settings, e.g. ["w/o prototype"]."""
    return [text for key, ablated, text in ABLATIONS
            if key in model_settings and ablated(model_settings[key])]


def method_labels() -> dict[str, str]:
    """Model name -> its label (the registry entry's `label`), in the report's row order (the
    entries' `table_row`, then the others in registration order)."""
    rows = sorted(REGISTRY.values(), key=lambda e: (e.table_row is None, e.table_row or 0))
    return {entry.name: entry.label for entry in rows}


def method_label(model: str, model_settings: dict[str, Any] | None = None) -> str:
    """The model's label (its registry entry's: "GeoDT", "CDT", "PDT" (Prompt-DT), "BCQ-L",
    "CPQ", "BC-All", "BC-Safe", ...), or a GeoDT variant such as "GeoDT w/o prototype".

    Several ablations are joined with ", "; a prototype count other than 0 and the default 8
    shows as "GeoDT (M=16)".
    """
    labels = method_labels()
    if model not in labels:
        raise ValueError(f"unknown model {model!r}; expected one of {', '.join(labels)}")
    if model != "geodt":
        return labels[model]
    settings = model_settings or {}
    label = labels[model]
    prototypes = settings.get("prototypes", DEFAULT_PROTOTYPES)
    if prototypes not in (0, DEFAULT_PROTOTYPES):
        label += f" (M={prototypes})"
    parts = ablations(settings)
    return f"{label} {', '.join(parts)}" if parts else label


def label_order(label: str) -> tuple:
    """Sort key of a method label: the model's row, then its Table 2 ablations in order."""
    base = label.split(" ", 1)[0]
    names = list(method_labels().values())
    parts = tuple(i for i, (_, _, text) in enumerate(ABLATIONS) if text in label)
    return (names.index(base) if base in names else len(names), len(parts), parts, label)


def family_order(family: str) -> tuple[int, ...]:
    """Sort key of a family ("car", "ball+car"): its robots in the order of dataset.envs."""
    return tuple(ROBOTS.index(r) if r in ROBOTS else len(ROBOTS) for r in family.split("+"))
