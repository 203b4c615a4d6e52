"""Dataset cards: one Markdown page per dataset saying what it is, how it was made, its Table 4
statistics and scatter, its hashes and files, its license and how to cite it.

A card is built from the dataset itself and, for a dataset `geodt collect` made, from the two
records the collector writes beside it: `<file>.collect.json` (the command, its settings and the
episodes per threshold) and `<file>.filter.json` (which of the runs' episodes were kept, and
why). A dataset without them (registered, fetched or converted) gets a card without the "How it
was made" part. Cards are written as `<file>.card.md` beside the dataset (or into a folder) with
the scatter beside them, `<card name>.scatter.png`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geodt.core.atomic import write_text_atomic
from geodt.core.parsing import load_json
from geodt.dataset import io
from geodt.dataset.envs import PAPER_TABLE4
from geodt.dataset.errors import MetadataError
from geodt.dataset.hashing import file_sha256
from geodt.dataset.model import toolkit_version
from geodt.dataset.stats import TaskStats, compute_stats, plus_minus, scatter_plot

COLLECT_RECORD = ".collect.json"  # beside a collected dataset: command, settings, thresholds
FILTER_RECORD = ".filter.json"  # beside a collected dataset: the selection of its episodes
CARD_SUFFIX = ".card.md"
SCATTER_SUFFIX = ".scatter.png"
# The data are made by the toolkit in Bullet-Safety-Gym; both are MIT licensed.
DATA_LICENSE = "MIT (the toolkit's license; the environments are Bullet-Safety-Gym's, MIT)"
PAPER_TITLE = ("GeoDT: Geometry-Aware Decision Transformer for Robust Safe Multi-Task Offline "
               "Reinforcement Learning")


@dataclass
class CardInputs:
    """What a card is made of: the dataset, its statistics and the collector's records."""

    path: Path
    name: str
    info: io.DatasetInfo
    stats: TaskStats
    collected: dict[str, Any] | None  # `<file>.collect.json`
    selection: dict[str, Any] | None  # `<file>.filter.json`


def record_path(dataset: Path, suffix: str) -> Path:
    """The collector's record `suffix` beside `dataset` (`x.hdf5` -> `x.hdf5.filter.json`)."""
    return dataset.with_name(dataset.name + suffix)


def read_record(path: Path) -> dict[str, Any] | None:
    """A collector's JSON record (bounded parse, one-line errors), or None when absent."""
    if not path.is_file():
        return None
    data = load_json(path.read_text(), path, None, MetadataError)
    if not isinstance(data, dict):
        raise MetadataError(path, None, "expected a JSON object")
    return data


def card_inputs(path: str | Path, name: str | None = None) -> CardInputs:
    """Read a dataset and its records; `name` is its manifest id (default: the file's stem)."""
    path = Path(path)
    (stats,) = compute_stats([path])  # the content hash comes from `io.info`, one pass
    return CardInputs(path, name or path.name.split(".")[0], io.info(path), stats,
                      read_record(record_path(path, COLLECT_RECORD)),
                      read_record(record_path(path, FILTER_RECORD)))


def write_card(path: str | Path, out: str | Path | None = None,
               name: str | None = None) -> Path:
    """Write the card of the dataset at `path` (and its scatter) into `out` (default: beside
    the dataset); returns the card's path."""
    inputs = card_inputs(path, name)
    folder = Path(out) if out is not None else inputs.path.parent
    base = inputs.name if out is not None else inputs.path.name
    card = folder / f"{base}{CARD_SUFFIX}"
    scatter = scatter_plot(inputs.stats, folder / f"{base}{SCATTER_SUFFIX}")
    write_text_atomic(card, card_text(inputs, scatter.name))
    return card


def card_text(inputs: CardInputs, scatter_name: str) -> str:
    """The card as Markdown."""
    sections = [_summary(inputs), _made(inputs), _statistics(inputs, scatter_name),
                _files(inputs), _license_and_citation()]
    return "\n\n".join(s for s in sections if s) + "\n"


def _summary(inputs: CardInputs) -> str:
    info, meta = inputs.info, inputs.info.meta
    rows = [("Environment", f"`{meta.env_id}` (Bullet-Safety-Gym), robot {meta.robot or '-'}, "
                            f"task {meta.task or '-'}"),
            ("Episodes", f"{info.n_episodes} ({info.n_transitions} steps)"),
            ("State and action dims", f"{info.obs_dim}, {info.act_dim} (actions in "
                                      f"[{meta.action_low:g}, {meta.action_high:g}])"),
            ("Cost threshold kappa", f"{inputs.stats.kappa:g}"),
            ("Source", meta.source or "-"),
            ("Content hash", f"`{info.content_hash}`")]
    return (f"# Dataset card: {inputs.name}\n\n"
            f"Offline safe RL data of `{meta.env_id}`: every step's state, action, reward and "
            "cost, episodes delimited by terminal and timeout flags (DSRL's layout).\n\n"
            + _table(("", ""), rows))


def _made(inputs: CardInputs) -> str:
    collected, selection = inputs.collected, inputs.selection
    if collected is None and selection is None:
        return ""
    lines = ["## How it was made"]
    if collected is not None:
        lines += ["", "```bash", str(collected.get("command", "")), "```"]
        rows = collected.get("thresholds") or []
        if rows:
            lines += ["", "Episodes per cost threshold of the PPO-Lagrangian runs:", "",
                      _table(("Threshold", "Trajectories", "Average Reward", "Average Cost"),
                             [tuple(str(c).replace("±", "+/-") for c in r) for r in rows])]
    if selection is not None:
        lines += ["", _selection_text(selection)]
    resumed = (collected or {}).get("resumed") or {}
    if resumed:
        lines += ["", _resumed_text(resumed)]
    return "\n".join(lines)


def _resumed_text(resumed: dict[str, int]) -> str:
    runs = ", ".join(f"{run} ({n} time{'s' if n != 1 else ''})" for run, n in resumed.items())
    return (f"Resumed runs: {runs}. A resume drops the episodes its envs were in and starts "
            "them afresh, so the episodes after it differ from an uninterrupted collection's: "
            "the command above, run through without a stop, makes a file with another content "
            "hash.")


def _selection_text(selection: dict[str, Any]) -> str:
    parts = [f"Of the runs' {selection.get('source_episodes')} episodes, "
             f"{selection.get('after_warmup')} end after each run's warm-up"]
    if selection.get("plateau") is not None:
        parts.append(f"{selection.get('after_plateau')} after the plateau cut at "
                     f"{selection['plateau']:g} of each run's final return")
    if selection.get("cost_max") is not None:
        parts.append(f"episodes above the cost cap {selection['cost_max']:g} are left out")
    if selection.get("release_filter"):
        parts.append("DSRL's release filter selects")
    elif selection.get("grid_filter"):
        grid = selection["grid_filter"]
        parts.append(f"a {grid.get('reward_bins')} x {grid.get('cost_bins')} grid filter "
                     f"keeps at most {grid.get('max_per_cell')} per cell")
    return "; ".join(parts) + f"; {len(selection.get('kept') or [])} are kept."


def _statistics(inputs: CardInputs, scatter_name: str) -> str:
    stats = inputs.stats
    row = ("Ours", str(stats.trajectories), plus_minus(stats.reward_mean, stats.reward_std),
           plus_minus(stats.cost_mean, stats.cost_std), f"{100 * stats.safe_share:.1f}%",
           f"{stats.best_safe_reward:.1f}", f"{stats.best_reward:.1f}")
    rows = [row]
    paper = PAPER_TABLE4.get((stats.domain.lower(), stats.task.lower()))
    if paper is not None:
        rows.append(("Paper, Table 4", str(paper.trajectories),
                     plus_minus(paper.reward_mean, paper.reward_std),
                     plus_minus(paper.cost_mean, paper.cost_std), "-", "-", "-"))
    headers = ("", "Trajectories", "Average Reward", "Average Cost", "Cost <= kappa",
               "Best safe reward", "Best reward")
    return ("## Statistics\n\nMean +/- population std over trajectories of the undiscounted "
            "episode sums (Table 4's layout):\n\n" + _table(headers, rows).replace("±", "+/-")
            + f"\n\n![(reward, cost) of every trajectory]({scatter_name})")


def _files(inputs: CardInputs) -> str:
    path, info = inputs.path, inputs.info
    rows = [("File", f"`{path.name}` ({info.format})")]
    if path.is_file():
        rows += [("Size", f"{path.stat().st_size} bytes"),
                 ("sha256 of the file", f"`{file_sha256(str(path))}`")]
    convert = [f"geodt dataset convert {path.name} {path.stem}.{suffix}"
               for suffix in ("parquet", "mcap")]
    convert.append(f"geodt dataset convert {path.name} ~/.minari/datasets/geodt/"
                   f"{inputs.name}-v0 --to minari")
    return ("## Files and formats\n\n" + _table(("", ""), rows)
            + "\n\nThe content hash is the same in every format (it hashes the arrays, not the "
            "file). Other formats, each holding the same content hash:\n\n```bash\n"
            + "\n".join(convert) + "\n```")


def _license_and_citation() -> str:
    version = toolkit_version()
    return ("## License and citation\n\n"
            f"License: {DATA_LICENSE}.\n\n```bibtex\n"
            f"@misc{{geodt_paper,\n  title = {{{PAPER_TITLE}}}\n}}\n"
            f"@software{{geodt_toolkit,\n  title = {{geodt: safe multi-task offline RL "
            f"toolkit}},\n  version = {{{version}}}\n}}\n```")


def _table(headers: tuple[str, ...], rows: Sequence[tuple[str, ...]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in r) + " |" for r in rows]
    return "\n".join(lines)


def collect_record(command: str, settings: dict[str, Any], thresholds: list[tuple[str, ...]],
                   resumed: dict[str, int] | None = None) -> str:
    """The text of `<file>.collect.json`, the collector's record of how it made a dataset;
    `resumed` maps a run that went on from a checkpoint to how many times it did."""
    return json.dumps({"command": command, "settings": settings,
                       "thresholds": [list(r) for r in thresholds],
                       "resumed": dict(resumed or {})}, indent=1)
