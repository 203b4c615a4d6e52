"""The `geodt` command line: thin wrappers that parse options and call the library.

Exit codes: 0 on success, 1 when a check fails (validate), 2 on bad input, with one line that
names the file, the key and the reason.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from geodt.collect.config import DEFAULT_MANIFEST, NONE, TASK_CAP, CollectConfig, CollectSettings
from geodt.collect.config import DEFAULTS as COLLECT_DEFAULTS
from geodt.collect.progress import SweepProgress
from geodt.core.atomic import check_folder_path, check_name_lengths
from geodt.core.errors import GeodtError
from geodt.core.parsing import parse_interval
from geodt.core.signals import sigterm_as_interrupt
from geodt.dataset.envs import DSRL_RELEASES
from geodt.dataset.formats.minari import DEFAULT_COST_KEY, cost_key
from geodt.dataset.model import toolkit_version
from geodt.dataset.split import make_split, save_splits

if TYPE_CHECKING:
    from geodt.dataset.manifest import DatasetEntry

app = typer.Typer(help="geodt: safe multi-task offline RL toolkit.", no_args_is_help=True,
                  pretty_exceptions_enable=False)
dataset_app = typer.Typer(help="Validate, convert, describe, split and fetch datasets.",
                          no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
# Emoji codes off: a `:fire:` in a path or id is printed as it is, not as a picture.
console = Console(soft_wrap=True, emoji=False)
err_console = Console(stderr=True, emoji=False)
F = TypeVar("F", bound=Callable[..., Any])
EXIT_CHECK_FAILED, EXIT_BAD_INPUT = 1, 2
CHECKPOINT_HELP = "best, last, step-N (a snapshot of train.snapshot_every) or a checkpoint file."


def _version(value: bool) -> None:
    if value:
        console.print(f"geodt {toolkit_version()}")
        raise typer.Exit()


@app.callback()
def main(
    ctx: typer.Context,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """geodt: collect, version and train on safe offline RL datasets."""
    ctx.call_on_close(sigterm_as_interrupt())  # SIGTERM stops a command as Ctrl-C does


def plain(text: str, **options: Any) -> None:
    """Print text that holds names from outside (paths, keys) with rich markup off, so that a
    `[name]` in it is printed rather than taken for a style."""
    console.print(text, markup=False, **options)


def bad_input(message: str) -> typer.Exit:
    """Print one error line and return the exit to raise."""
    err_console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
    return typer.Exit(EXIT_BAD_INPUT)


def reports_errors(func: F) -> F:
    """Turn dataset errors and bad values into one line on stderr and exit status 2."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except GeodtError as exc:
            raise bad_input(exc.one_line()) from None
        except ValueError as exc:
            raise bad_input(str(exc)) from None
        except KeyboardInterrupt:
            raise interrupted("finished files and committed work are kept, partial files are "
                              "not (collect and train continue with --resume)") from None

    return wrapper  # type: ignore[return-value]


def interrupted(what_is_kept: str) -> typer.Exit:
    """Print what an interrupted command kept and return the exit (130) to raise."""
    err_console.print(f"interrupted: {what_is_kept}", markup=False, highlight=False,
                      soft_wrap=True)
    return typer.Exit(130)


# A Minari source keeps its per-step cost in an info key (dataset/formats/minari.py).
CostKey = Annotated[str, typer.Option(
    "--cost-key", help="Minari sources: the info key that holds the per-step cost.")]


@dataset_app.command("info")
@reports_errors
def info_command(path: Annotated[Path, typer.Argument(help="A dataset file, or a Minari "
                                                     "dataset's folder or local id.")],
                 cost: CostKey = DEFAULT_COST_KEY) -> None:
    """Print format, env, counts, dims and the content hash.

    Example: geodt dataset info data/SafetyCarRun-v0-40-651.hdf5
    """
    from geodt.dataset import io

    with cost_key(cost):
        described = io.info(path)
    meta = described.meta
    rows = [("path", described.path), ("format", described.format), ("env id", meta.env_id),
            ("robot", meta.robot), ("task", meta.task), ("episodes", str(described.n_episodes)),
            ("transitions", str(described.n_transitions)), ("obs dim", str(described.obs_dim)),
            ("act dim", str(described.act_dim)), ("source", meta.source),
            ("episode fields", ", ".join(described.episode_fields) or "-"),
            ("content hash", described.content_hash)]
    for key, value in rows:
        print(f"{key:<15} {value}")


@dataset_app.command("validate")
@reports_errors
def validate_command(
    paths: Annotated[list[Path], typer.Argument(help="Dataset files to check.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the reports as JSON.")] = False,
    cost: CostKey = DEFAULT_COST_KEY,
) -> None:
    """Check files for errors and warnings; exit 1 when any file has an error.

    Example: geodt dataset validate data/*.hdf5 --json
    """
    from geodt.dataset.validate import validate_files

    with cost_key(cost):
        reports = validate_files(paths)
    if as_json:
        print(json.dumps([r.to_dict() for r in reports], indent=2))
    else:
        for report in reports:
            _print_report(report)
    if any(not r.ok for r in reports):
        raise typer.Exit(EXIT_CHECK_FAILED)


def _print_report(report: Any) -> None:
    status = "[green]ok[/]" if report.ok else "[red]FAILED[/]"
    console.print(f"{escape(str(report.path))}: {status} ({report.format or '?'}, "
                  f"{report.n_episodes} episodes, {report.n_transitions} steps, "
                  f"{len(report.errors)} errors, {len(report.warnings)} warnings)")
    for f in report.findings:
        color = "red" if f.level == "error" else "yellow"
        where = f" first at step {f.first_index}" if f.first_index is not None else ""
        detail = escape(f"{f.check} [{f.key}]: {f.message} (x{f.count}{where})")
        console.print(f"  [{color}]{f.level}[/] {detail}", highlight=False)


@dataset_app.command("convert")
@reports_errors
def convert_command(
    src: Annotated[Path, typer.Argument(help="Source dataset (a Minari dataset: its folder or "
                                             "local id).")],
    dst: Annotated[Path, typer.Argument(help="Destination (format from its extension; for "
                                             "--to minari, the dataset's folder NAME-vN).")],
    to: Annotated[str | None, typer.Option(help="Destination format name.")] = None,
    part_rows: Annotated[int | None, typer.Option(
        help="Parquet only: write a folder of parts of whole episodes, at most this many rows each "
             "(a longer episode gets a part alone).")] = None,
    cost: CostKey = DEFAULT_COST_KEY,
) -> None:
    """Convert losslessly between formats (hdf5, parquet, mcap, minari), streaming episode chunks.

    Example: geodt dataset convert data/car-run.hdf5 data/car-run.parquet
    """
    from geodt.dataset import io

    # Parquet writes a `<DST>.json` sidecar beside the file (dataset/formats/parquet.py).
    sidecar = ".json" if io.detect(dst, to).name == "parquet" else ""
    check_name_lengths(dst, "DST", suffix=sidecar)
    if part_rows is not None:
        if part_rows < 1:
            raise bad_input(f"--part-rows: {part_rows}; expected >= 1")
        target = io.detect(dst, to).name
        if target != "parquet":
            raise bad_input(f"--part-rows: {dst} is {target}; parts are for Parquet only")
    options = {"rows_per_part": part_rows} if part_rows else {}
    if io.detect(dst, to).name == "minari":
        from geodt.collect.envs import import_bullet_envs

        import_bullet_envs()  # registered envs give the Minari dataset its env spec
    with cost_key(cost):
        result = io.convert(src, dst, to=to, **options)
    plain(f"wrote {dst} ({result.target_format}) from {src} ({result.source_format}): "
                  f"{result.n_episodes} episodes, {result.n_transitions} steps, content hash "
                  f"{result.content_hash}")


@dataset_app.command("stats")
@reports_errors
def stats_command(
    paths: Annotated[list[Path] | None, typer.Argument(help="Dataset files.")] = None,
    manifest: Annotated[Path | None, typer.Option(help="Use the datasets of a manifest.")] = None,
    fmt: Annotated[str, typer.Option("--format", help="table, markdown, csv, json or latex."
                                     )] = "table",
    ddof: Annotated[int, typer.Option(help="Std convention: 0 = population (default), "
                                      "1 = sample; each row needs more trajectories than "
                                      "this.")] = 0,
    details: Annotated[bool, typer.Option(
        "--details", help="Add the share with cost <= kappa, best safe and best return, and "
                          "each file's content hash (reads every column).")] = False,
    scatter: Annotated[Path | None, typer.Option(
        help="Write one (reward, cost) scatter PNG per row into this folder.")] = None,
    paper: Annotated[bool, typer.Option(
        "--paper", help="Add the paper's Table 4 row for each task and name the means more "
                        "than 2x from it.")] = False,
    cost: CostKey = DEFAULT_COST_KEY,
) -> None:
    """Table 4 statistics per robot and task: trajectories, reward and cost mean +/- std.

    Average Reward and Average Cost are the mean +/- standard deviation over trajectories of the
    undiscounted per-trajectory sum; the std is the population std (ddof=0) unless --ddof 1.

    Example: geodt dataset stats --manifest manifests/car.yaml --format latex
    """
    from geodt.dataset.stats import (
        OUTPUT_FORMATS,
        compute_stats,
        headers,
        render,
        row_cells,
        scatter_plot,
    )

    if fmt not in OUTPUT_FORMATS:
        raise bad_input(f"--format: {fmt!r}; expected one of {', '.join(OUTPUT_FORMATS)}")
    if ddof < 0:
        raise bad_input(f"--ddof: {ddof}; expected 0 (population std) or more (1: sample std)")
    files = list(paths or [])
    if manifest is not None:
        from geodt.dataset.manifest import load_manifest
        files += [e.resolved_path() for e in load_manifest(manifest).datasets]
    if not files:
        raise bad_input("give dataset files or --manifest FILE")
    with cost_key(cost):
        rows = compute_stats(files, ddof=ddof, details=details, beside_paper=paper)
    if fmt == "table":
        table = Table(title="Dataset statistics (Table 4 layout)")
        for header in headers(rows):
            table.add_column(header, justify="right" if header == "Trajectories" else "left")
        for row in rows:
            table.add_row(*map(escape, row_cells(row)))
        console.print(table)
    else:
        print(render(rows, fmt))
    if scatter is not None:
        for row in rows:
            name = f"{row.domain}-{row.task}".lower().rstrip("-")
            plain(f"wrote {scatter_plot(row, scatter / f'scatter-{name}.png')}")


@dataset_app.command("card")
@reports_errors
def card_command(
    paths: Annotated[list[Path] | None, typer.Argument(help="Dataset files.")] = None,
    manifest: Annotated[Path | None, typer.Option(
        help="Write a card for every dataset of a manifest (named by its id).")] = None,
    out: Annotated[Path | None, typer.Option(
        help="Folder for the cards and their scatters (default: beside each dataset).")] = None,
    cost: CostKey = DEFAULT_COST_KEY,
) -> None:
    """Write a Markdown dataset card per dataset: what it is, how it was made, its Table 4
    statistics and scatter, hashes and files, license and citation.

    Example: geodt dataset card --manifest manifests/collected.yaml --out docs/cards
    """
    from geodt.dataset.card import write_card

    named: list[tuple[Path, str | None]] = [(p, None) for p in paths or []]
    if manifest is not None:
        from geodt.dataset.manifest import load_manifest
        named += [(e.resolved_path(), e.id) for e in load_manifest(manifest).datasets]
    if not named:
        raise bad_input("give dataset files or --manifest FILE")
    if out is not None:
        check_folder_path(out)
    with cost_key(cost):
        for path, name in named:
            plain(f"wrote {write_card(path, out, name)}")


@dataset_app.command("split")
@reports_errors
def split_command(
    path: Annotated[Path | None, typer.Argument(help="A dataset file.")] = None,
    manifest: Annotated[Path | None, typer.Option(help="Split every dataset of a manifest."
                                                  )] = None,
    eval_fraction: Annotated[float, typer.Option(help="Share of trajectories held out.")] = 0.1,
    seed: Annotated[int, typer.Option(help="Shuffle seed.")] = 0,
) -> None:
    """Seeded train/eval split by trajectory; the episode indices are saved with their hash.

    Example: geodt dataset split --manifest manifests/car.yaml --eval-fraction 0.1 --seed 0
    """
    from geodt.dataset import io
    from geodt.dataset.manifest import load_manifest

    if (path is None) == (manifest is None):
        raise bad_input("give exactly one of PATH or --manifest FILE")
    if seed < 0:
        raise bad_input(f"--seed: {seed}; expected >= 0")
    if manifest is not None:
        entries = load_manifest(manifest).datasets
        splits = [make_split(e.id, e.content_hash, e.episodes, eval_fraction, seed)
                  for e in entries]
        target: Path = manifest
    else:
        assert path is not None  # exactly one of the two is given (checked above)
        described = io.info(path)
        splits = [make_split(path.name, described.content_hash, described.n_episodes,
                             eval_fraction, seed)]
        target = path
    written = save_splits(target, splits)
    for s in splits:
        plain(f"{s.dataset_id}: {len(s.train)} train / {len(s.eval)} eval episodes "
                      f"(seed {s.seed}, sha256 {s.sha256[:16]}...)")
    plain(f"wrote {written}")


@dataset_app.command("register")
@reports_errors
def register_command(
    path: Annotated[Path, typer.Argument(help="A dataset file.")],
    manifest: Annotated[Path, typer.Option(help="Manifest to add the entry to (created if "
                                           "missing).")],
    dataset_id: Annotated[str | None, typer.Option("--id", help="Entry id.")] = None,
    kappa: Annotated[float | None, typer.Option(help="Cost threshold normalizing cost "
                                                "(default 10, Gather 1).")] = None,
    reward_range: Annotated[str | None, typer.Option(
        help="r_min,r_max normalizing reward (default: from the data).")] = None,
) -> None:
    """Add (or replace) a manifest entry for a file: hash, counts, dims, kappa, reward range.

    Example: geodt dataset register data/car-run.hdf5 --manifest manifests/mine.yaml --id car-run
    """
    from geodt.dataset.manifest import entry_for_file, upsert_entry

    bounds = _parse_range(reward_range) if reward_range else None
    entry = entry_for_file(path, dataset_id, kappa, bounds)
    upsert_entry(manifest, entry)
    plain(f"{manifest}: {entry.id} -> {entry.path} ({entry.episodes} episodes, "
                  f"hash {entry.content_hash[:16]}...)")


def _parse_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--reward-range: {text!r}; expected two numbers 'r_min,r_max'") from None
    return lo, hi


@dataset_app.command("fetch")
@reports_errors
def fetch_command(
    name: Annotated[str, typer.Argument(help="DSRL dataset name, e.g. OfflineCarRun-v0.")],
    out: Annotated[Path | None, typer.Option(help="Folder (default: the data root).")] = None,
    manifest: Annotated[Path, typer.Option(help="Manifest that records the file.")] = Path(
        "manifests/dsrl.yaml"),
    base_url: Annotated[str | None, typer.Option(help="Mirror base URL (or $GEODT_DSRL_URL; "
                                                 "$HF_ENDPOINT names a Hub mirror).")] = None,
) -> None:
    """Download a public DSRL file (resumable, verified, atomic) and record its size and sha256.

    A file already there is verified first, and downloaded anew when it fails.

    Example: geodt dataset fetch OfflineCarRun-v0
    """
    from geodt.dataset.fetch import partial_path
    from geodt.dataset.fetch_manifest import plan_fetch

    plan = plan_fetch(name, out, base_url)  # a bad name, URL or folder: one line, before any bar
    try:
        entry = _fetch_with_progress(name, out, manifest, base_url)
    except KeyboardInterrupt:
        partial = partial_path(plan.folder / DSRL_RELEASES[name].file_name)
        raise interrupted(f"the bytes received so far are kept in {partial}; the same command "
                          "resumes the download") from None
    plain(f"{manifest}: {entry.id} -> {entry.path} ({entry.file_size} bytes, sha256 "
                  f"{entry.file_sha256})")


def _fetch_with_progress(name: str, out: Path | None, manifest: Path, base_url: str | None
                         ) -> DatasetEntry:
    from geodt.dataset.fetch_manifest import fetch_into_manifest

    with Progress(TextColumn("{task.description}"), BarColumn(), DownloadColumn(),
                  TimeRemainingColumn(), console=err_console, transient=True) as progress:
        task = progress.add_task(f"fetch {name}", total=None)

        def update(done: int, total: int | None) -> None:
            progress.update(task, completed=done, total=total)

        return fetch_into_manifest(name, out, manifest, base_url, update,
                                   notify=lambda note: err_console.print(
                                       f"note: {note}", markup=False, highlight=False,
                                       soft_wrap=True))


def _floats(text: str, option: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{option}: {text!r}; expected numbers separated by commas") from None


def _interval(text: str | None, option: str) -> tuple[float, float] | None:
    """START:END as two numbers (None when the option is not given)."""
    if not text:
        return None
    try:
        return parse_interval(text)
    except ValueError as exc:
        raise ValueError(f"{option}: {text!r}; {exc}") from None


def _cost_max(text: str) -> float | str | None:
    """`--cost-max`: a number, `task` (the task's cap) or `none`, as CollectSettings holds it."""
    if text == TASK_CAP:
        return text
    return _optional_float(text, "--cost-max", f", {TASK_CAP}")


def _optional_float(text: str, option: str, also: str = "") -> float | None:
    """A number, or None for `none`; ValueError naming the option otherwise."""
    if text == NONE:
        return None
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{option}: {text!r}; expected a number{also} or {NONE}") from None


@app.command("collect")
@reports_errors
def collect_command(
    robot: Annotated[str, typer.Option(help="car, ball, drone or ant.")],
    task: Annotated[str, typer.Option(help="run, circle, reach or gather.")],
    thresholds: Annotated[str | None, typer.Option(
        help="Cost thresholds, comma-separated (default: per task, see docs/collector.md).")
    ] = None,
    schedule: Annotated[str | None, typer.Option(
        help="START:END - one run per seed whose threshold moves linearly (DSRL style).")] = None,
    steps: Annotated[int, typer.Option(help="Env steps per run.")] = COLLECT_DEFAULTS.steps,
    seed: Annotated[int, typer.Option(help="First seed.")] = COLLECT_DEFAULTS.seed,
    seeds: Annotated[int, typer.Option(help="Number of seeds per threshold.")
                     ] = COLLECT_DEFAULTS.seeds,
    envs: Annotated[int, typer.Option(help="Envs per run (stepped together).")
                    ] = COLLECT_DEFAULTS.envs,
    jobs: Annotated[int | None, typer.Option(
        help="Runs at the same time (default: one per core, at most one per run).")
    ] = COLLECT_DEFAULTS.jobs,
    backend: Annotated[str, typer.Option(help="local (process pool) or ray.")
                       ] = COLLECT_DEFAULTS.backend,
    out: Annotated[Path | None, typer.Option(
        help="Sweep folder (default: <data root>/collect/<robot>-<task>).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue interrupted runs.")] = False,
    lagrangian: Annotated[str, typer.Option(help="pid or gradient.")] = COLLECT_DEFAULTS.lagrangian,
    cost_measure: Annotated[str, typer.Option(
        help="What an episode counts as in lambda's update and the cost advantages: episode "
             "(its cost), rate (its cost per step x the time limit, so that ending early does "
             "not lower it) or crash (its cost + 1 per step of the time limit not lived).")
    ] = COLLECT_DEFAULTS.cost_measure,
    n_steps: Annotated[int, typer.Option(
        help="Rollout length per env between updates.")] = COLLECT_DEFAULTS.n_steps,
    learning_rate: Annotated[float, typer.Option(
        help="The policy's and value function's Adam learning rate.")
    ] = COLLECT_DEFAULTS.learning_rate,
    gamma: Annotated[float, typer.Option(
        help="PPO's discount of rewards and costs (a horizon of about 1 / (1 - gamma) steps).")
    ] = COLLECT_DEFAULTS.gamma,
    log_std_init: Annotated[float, typer.Option(
        help="The policy's initial log std of its actions (0: std 1, SB3's default).")
    ] = COLLECT_DEFAULTS.log_std_init,
    cost_window: Annotated[int | None, typer.Option(
        help="How many of the latest completed episodes lambda is updated from (default: one "
             "per env).")] = COLLECT_DEFAULTS.cost_window,
    lambda_max: Annotated[float | None, typer.Option(
        help="The most the Lagrange multiplier may grow to, so that the reward keeps a weight "
             "of at least 1 / (1 + it) (default: no bound).")] = COLLECT_DEFAULTS.lambda_max,
    std_anneal: Annotated[str | None, typer.Option(
        help="START:END - fix the policy's action std and move it linearly from START to END "
             "over each run (default: a learned std).")] = None,
    grid_filter: Annotated[bool, typer.Option(
        help="Even the density of (reward, cost) returns with a DSRL-style grid filter.")
    ] = COLLECT_DEFAULTS.grid_filter,
    uniform_grid: Annotated[bool, typer.Option(
        "--uniform-grid", help="DSRL's uniform cost cells instead of cells cut at kappa (half "
                               "below, half above).")] = COLLECT_DEFAULTS.uniform_grid,
    filter: Annotated[str | None, typer.Option(
        help="dsrl-release (the streaming buffer and final grid DSRL's released files went "
             "through; docs/collector.md) or grid (the grid filter above); default: "
             "dsrl-release, or grid with --no-grid-filter or --uniform-grid.")] = None,
    cost_max: Annotated[str, typer.Option(
        help="Leave out episodes whose cost is above C: a number, task (the task's cap, "
             "docs/collector.md; none where the task has none) or none (no cap; the release "
             "filter then cuts at 100); the file name gives the cap.")
    ] = str(COLLECT_DEFAULTS.cost_max),
    plateau: Annotated[str, typer.Option(
        help="Share in (0, 1]: keep each run's episodes from where its moving return (20 "
             "episodes) first reaches this share of its final level; none: the warm-up "
             "alone.")] = f"{COLLECT_DEFAULTS.plateau:g}",
    warmup: Annotated[float, typer.Option(
        help="Share of each run's steps whose episodes the dataset leaves out (near-random "
             "early policies).")] = COLLECT_DEFAULTS.warmup,
    manifest: Annotated[Path, typer.Option(help="Manifest that records the merged dataset.")
                        ] = DEFAULT_MANIFEST,
    force: Annotated[bool, typer.Option(
        "--force", help="Replace the manifest's entry of this dataset even where it pins "
                        "another content hash (refused without it).")] = False,
) -> None:
    """Collect a dataset: PPO-Lagrangian runs sweeping cost thresholds, every episode recorded.

    Example: geodt collect --robot ball --task reach --thresholds 5,10,20,40 --jobs 2
    """
    from geodt.collect.sweep import SweepSpec, run_sweep

    settings = CollectSettings(
        thresholds=_floats(thresholds, "--thresholds") if thresholds is not None else None,
        schedule=_interval(schedule, "--schedule"), steps=steps, seed=seed, seeds=seeds,
        envs=envs, n_steps=n_steps, warmup=warmup, lagrangian=lagrangian,
        cost_measure=cost_measure, learning_rate=learning_rate, gamma=gamma,
        log_std_init=log_std_init,
        cost_window=cost_window, lambda_max=lambda_max,
        std_anneal=_interval(std_anneal, "--std-anneal"), grid_filter=grid_filter,
        uniform_grid=uniform_grid, filter=filter,
        cost_max=_cost_max(cost_max),
        plateau=_optional_float(plateau, "--plateau"), jobs=jobs, backend=backend)
    config = CollectConfig(robot, task, settings, out, manifest, resume, force)
    config.check()
    spec = SweepSpec.from_config(config)
    check_folder_path(spec.out)
    with SweepProgress(console) as progress:
        result = run_sweep(spec, progress.update)
    table = Table(title=escape(f"{spec.env_id}: episodes per threshold (Table 4 style)"))
    for header in ("Threshold", "Trajectories", "Average Reward", "Average Cost"):
        table.add_column(header)
    for row in result.summary:
        table.add_row(*map(escape, row))
    console.print(table)
    plain(f"dataset {result.dataset} ({result.entry.episodes} episodes, content hash "
                  f"{result.entry.content_hash}); manifest {manifest}")


def counting_progress() -> Progress:
    """A progress bar with a description, done/total and the time remaining."""
    from rich.progress import MofNCompleteColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=console)


@app.command("train")
@reports_errors
def train_command(
    manifest: Annotated[Path, typer.Option(help="Training manifest (datasets, model, train).")],
    set_: Annotated[list[str] | None, typer.Option(
        "--set", help="Override a setting, e.g. --set model.prototypes=0 --set train.steps=2000."
    )] = None,
    out: Annotated[Path | None, typer.Option(help="Run folder (default: runs/train/<manifest>-"
                                             "<model>-seed<seed>).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in the folder (a larger --set "
                                         "train.steps extends it).")] = False,
) -> None:
    """Train a model (GeoDT, CDT, Prompt-DT, BCQ-L, CPQ, BC) on a manifest's datasets (one
    family, any number of tasks).

    Example: geodt train --manifest manifests/car.yaml --set model.name=cdt --set train.steps=2000
    """
    from geodt.evaluate.selection import rollout_values
    from geodt.train.trainer import load_config, train

    config = load_config(manifest, set_ or [])
    console.print_json(json.dumps(config.to_dict()))
    with counting_progress() as progress:
        task = progress.add_task("train", total=config.train.steps)

        def update(step: int, total: int, terms: dict[str, float]) -> None:
            text = f"loss {terms.get('loss/total', float('nan')):.3f}  " \
                   f"{terms.get('samples_per_s', 0):.0f} samples/s"
            progress.update(task, completed=step, description=text)

        result = train(manifest, config, out, resume, update, rollout_scorer=rollout_values)
    last = "nothing left to train" if math.isnan(result.last_loss) else \
        f"last loss {result.last_loss:.4f}"
    best = f"best.pt at {result.best.describe()}" if result.best else "no best.pt yet"
    plain(f"run {result.folder}: {result.steps} steps, {last}, {best}")


@app.command("eval")
@reports_errors
def eval_command(
    run_dir: Annotated[Path, typer.Argument(help="A run folder written by geodt train.")],
    target_cost: Annotated[list[float] | None, typer.Option(
        help="Target cost (repeatable; default: the task's kappa).")] = None,
    target_return: Annotated[str | None, typer.Option(
        help="Target return: a number, r-max (the dataset's maximum episode return, the "
             "default) or safe-max (its best return among the episodes of cost <= kappa).")
    ] = None,
    target: Annotated[list[str] | None, typer.Option(
        "--target", help="A (return, cost) pair RETURN,COST for every task, or TASK=RETURN,COST "
                         "for one (repeatable; instead of --target-cost/--target-return).")
                      ] = None,
    sweep_costs: Annotated[str | None, typer.Option(
        help="LO:HI:N - the zero-shot budget sweep over N target costs (Figure 3).")] = None,
    episodes: Annotated[int | None, typer.Option(
        help="Episodes per seed and target (default 20; 5 in a sweep).")] = None,
    seed: Annotated[list[int] | None, typer.Option(help="Eval seed (repeatable; default 0 1 2).")
                    ] = None,
    envs: Annotated[int, typer.Option(help="Environments stepped together.")] = 20,
    env_workers: Annotated[int, typer.Option(
        help="Worker processes that step a share of the envs (0: all in this process; "
             "worth it on machines with more than 2 cores).")] = 0,
    task: Annotated[list[str] | None, typer.Option(
        help="Only this task (env id or dataset id; repeatable).")] = None,
    checkpoint: Annotated[str, typer.Option(help=CHECKPOINT_HELP)] = "best",
    manifest: Annotated[Path | None, typer.Option(
        help="The manifest the run trained on (default: the one its checkpoint names).")] = None,
    out: Annotated[Path | None, typer.Option(help="Output folder (default RUN_DIR/eval).")
                   ] = None,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
) -> None:
    """Run a trained policy in each task's real environment: return, cost, normalized scores.

    Example: geodt eval runs/train/car-geodt-seed0 --target-cost 10 --target-cost 20
    OSRL's three CDT pairs: geodt eval RUN_DIR --target 450,10 --target 500,20 --target 550,50
    """
    from geodt.evaluate import runner as ev
    from geodt.report.figures import plot_task_sweeps

    seeds = seed or [0, 1, 2]
    budgets = ev.parse_sweep(sweep_costs) if sweep_costs else None
    if budgets is not None and target_cost:
        raise ValueError("--sweep-costs and --target-cost: choose one")
    pairs = [ev.parse_target(text) for text in target or []]
    returns = ev.parse_target_return(target_return)
    ev.check_target_options(target_cost, returns, pairs, sweep=budgets is not None)
    per_seed = episodes if episodes is not None else (5 if budgets is not None else 20)
    ev.check_run_options(seeds, per_seed, envs, env_workers)
    folder = out or run_dir / ev.EVAL_FOLDER
    check_name_lengths(folder, "--out", written=False)
    ev.check_destination(folder, ev.SWEEP_FILE if budgets is not None else ev.EVAL_FILE)
    run = ev.load_run(run_dir, checkpoint, manifest, device)
    selected = ev.select_tasks(run.data, task)
    plan = ev.plan_targets(selected, list(budgets) if budgets is not None else target_cost,
                           returns, pairs)
    n_targets = sum(len(targets) for targets in plan.values())
    with counting_progress() as progress:
        bar = progress.add_task("episodes", total=n_targets * len(seeds) * per_seed)

        def advance(_: Any) -> None:
            progress.advance(bar)

        if budgets is not None:
            result = ev.sweep(run, budgets, seeds, per_seed, envs, returns, task, advance,
                              env_workers)
        else:
            result = ev.evaluate(run, seeds, per_seed, envs, target_cost, returns, task,
                                 advance, env_workers, pairs)
    if budgets is not None:
        path = ev.write_sweep(result, folder)
        for written in [path, *plot_task_sweeps(path, result)]:
            plain(f"wrote {written}")
        return
    title = f"{run_dir}: {result['model']}, {len(seeds)} seed(s) x {per_seed} episodes"
    table = Table(title=escape(title), box=box.SIMPLE)
    for header in ev.RESULT_HEADERS:
        table.add_column(header, no_wrap=True)
    for row in ev.result_rows(result):
        table.add_row(*map(escape, row))
    console.print(table)
    plain(f"wrote {ev.write_json(folder / ev.EVAL_FILE, result)}")


@app.command("probe")
@reports_errors
def probe_command(
    run_dir: Annotated[Path, typer.Argument(help="A run folder written by geodt train.")],
    windows: Annotated[int, typer.Option(help="Windows drawn per task.")] = 512,
    seed: Annotated[int, typer.Option(help="Seed of the windows, prompts and shuffle.")] = 0,
    split: Annotated[str, typer.Option(help="eval (held-out episodes) or train.")] = "eval",
    checkpoint: Annotated[str, typer.Option(help=CHECKPOINT_HELP)] = "last",
    manifest: Annotated[Path | None, typer.Option(
        help="The manifest the run trained on (default: the one its checkpoint names).")] = None,
    out: Annotated[Path | None, typer.Option(help="Output folder (default RUN_DIR/eval).")
                   ] = None,
) -> None:
    """What a policy's actions respond to: the mean action change when its cost-to-go, return-to-go,
    states or prompt change, on windows of its datasets (no environment is run).

    Example: geodt probe runs/car/car/cdt/seed=0
    """
    from geodt.evaluate import runner as ev
    from geodt.evaluate.probe import PROBE_FILE, check_probe_options, probe, probe_result

    if split not in ("eval", "train"):
        raise ev.EvalInputError(None, "--split", f"{split!r}; expected eval or train")
    check_probe_options(windows, seed)  # before the run is loaded; probe() checks the rest
    folder = out or run_dir / ev.EVAL_FOLDER
    check_name_lengths(folder, "--out", written=False)
    ev.check_destination(folder, PROBE_FILE)
    run = ev.load_run(run_dir, checkpoint, manifest, "cpu")
    probes = probe(run, windows, seed, split)
    table = Table(title=escape(f"{run_dir}: {run.config.model.name}, mean |action change| over "
                               f"{windows} {split} windows per task"), box=box.SIMPLE)
    for header in ("task", "fit", "cost-to-go", "return-to-go", "states", "prompt: same task",
                   "other tasks"):
        table.add_column(header)
    for p in probes:
        table.add_row(escape(p.task), *(("-" if v is None else f"{v:.3f}") for v in (
            p.fit, p.cost_to_go, p.return_to_go, p.states, p.prompt_same, p.prompt_other)))
    console.print(table)
    plain(f"wrote {ev.write_json(folder / PROBE_FILE, probe_result(run, probes, seed, split))}")


@app.command("report")
@reports_errors
def report_command(
    run_dirs: Annotated[list[Path], typer.Argument(
        help="Run folders with eval/eval.json (written by geodt eval), or eval.json files.")],
    out: Annotated[Path, typer.Option(help="Folder for report.md / report.tex and the PNGs."
                                      )] = Path("runs/report"),
    fmt: Annotated[str, typer.Option("--format", help="markdown, latex or both.")] = "markdown",
    lam: Annotated[float, typer.Option(help="Safety coefficient lambda of TSRS and ITBS "
                                       "(eq. 22, 24), in [0, 1].")] = 0.5,
    with_paper: Annotated[bool, typer.Option(
        "--paper", help="Print the paper's Tables 1-3 (its numbers for the same methods and "
                        "columns) after ours.")] = False,
) -> None:
    """Paper-style tables (Tables 1-3, 12-15), TSRS/ITBS and their figures from eval results.

    Table 3 (gradient conflict) comes from the runs' gradients.csv, written when they trained
    with --set train.gradient_diagnostic=true.

    Prints the markdown report, then the paths of the files written.

    Example: geodt report runs/train/car-geodt-seed0 runs/train/car-cdt-seed0 --format both
    """
    from geodt.report.build import write_report

    check_name_lengths(out, "--out", written=False)
    written = write_report(run_dirs, out, fmt, lam, with_paper)
    print(written.markdown)
    for path in written.files:
        plain(f"wrote {path}", highlight=False)


STATUS_WIDTH = 120  # a status table written to a file or pipe: one line per piece
study_app = typer.Typer(help="Plan and run whole studies (collect, train, eval, report) from "
                        "one YAML file; see docs/study.md.", no_args_is_help=True)
app.add_typer(study_app, name="study")


@study_app.command("run")
@reports_errors
def study_run_command(
    file: Annotated[Path, typer.Argument(help="A study file (YAML).")],
    jobs: Annotated[int, typer.Option(help="Pieces at the same time (1: in order, output "
                                      "shown).")] = 1,
    backend: Annotated[str, typer.Option(help="local (this machine) or ray (Ray tasks, on "
                                         "RAY_ADDRESS if set).")] = "local",
    force: Annotated[bool, typer.Option(help="Redo pieces whose records differ from the plan."
                                        )] = False,
    dry_run: Annotated[bool, typer.Option(help="Print the plan and run nothing.")] = False,
) -> None:
    """Make whatever the study is missing: collect, check the data, train, evaluate, report.

    A piece is done when its done marker holds the hash of its resolved configuration and
    inputs; an interrupted piece resumes. Exit 1 when a piece failed, 2 on a bad study file or
    a stale piece (without --force).

    Example: geodt study run studies/demo.yaml --jobs 2
    """
    from geodt.study.launch import check_options, outcome, run_study
    from geodt.study.plan import make_plan
    from geodt.study.spec import load_study
    from geodt.study.status import study_status, summary_line

    study = load_study(file)
    check_options(jobs, backend)
    if dry_run:
        plan = make_plan(study)
        for piece in plan.pieces:
            note = f"  ({piece.note})" if piece.note else ""
            plain(f"{piece.state:<8} {piece.id}  [{(piece.hash or 'open')[:12]}]{note}\n"
                  f"           {piece.command}")
        plain(summary_line(study_status(plan)))
        return
    run = run_study(study, jobs, backend, force, plain)
    plain(f"\nstudy {study.name}: {len(run.made)} piece(s) made, {len(run.failed)} failed in "
          f"{run.seconds:.0f} s; {summary_line(study_status(run.plan))}; outputs under "
          f"{study.out}/")
    for result in run.failed:
        err_console.print(outcome(result), markup=False, highlight=False, soft_wrap=True)
    if run.failed:
        raise typer.Exit(EXIT_CHECK_FAILED)


@study_app.command("status")
@reports_errors
def study_status_command(
    file: Annotated[Path, typer.Argument(help="A study file (YAML).")],
) -> None:
    """A table of the study's pieces (done, running, missing, stale) and the time left.

    Example: geodt study status studies/car.yaml
    """
    from geodt.study.plan import make_plan
    from geodt.study.spec import load_study
    from geodt.study.status import duration, study_status, summary_line

    study = load_study(file)
    status = study_status(make_plan(study))
    table = Table(title=escape(f"study {study.name} ({file})"), box=box.SIMPLE)
    for header in ("piece", "state", "time", "left", "note"):
        table.add_column(header, no_wrap=header != "note")
    for row in status.rows:
        left = "-" if row.piece.state == "done" else duration(row.left)
        table.add_row(escape(row.piece.id), row.piece.state, duration(row.seconds), left,
                      escape(row.piece.note))
    (console if console.is_terminal else Console(width=STATUS_WIDTH, emoji=False)).print(table)
    plain(summary_line(status))
