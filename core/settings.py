"""Differences between two nested configurations: what a resume may and may not change."""

from __future__ import annotations

from typing import Any


def _flatten(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def changed_settings(saved: dict[str, Any], now: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """`section.key` -> (saved value, new value) of every setting that differs between two
    nested configurations (`RunConfig.to_dict()`, a collection job's settings); a missing
    setting reads as None."""
    old, new = _flatten(saved), _flatten(now)
    return {key: (old.get(key), new.get(key)) for key in dict.fromkeys([*old, *new])
            if old.get(key) != new.get(key)}


def refused_change(saved: dict[str, Any], now: dict[str, Any],
                   allowed: tuple[str, ...] | frozenset[str],
                   saved_in: str) -> tuple[str, str] | None:
    """(key, "OLD in the SAVED_IN, NEW now (and N more)") of the first setting that differs
    between two configurations beyond `allowed`, or None when none does."""
    refused = {k: v for k, v in changed_settings(saved, now).items() if k not in allowed}
    if not refused:
        return None
    key, (old, new) = next(iter(refused.items()))
    others = f" (and {len(refused) - 1} more)" if len(refused) > 1 else ""
    return key, f"{old!r} in the {saved_in}, {new!r} now{others}"
