"""Dataset-layer benchmark: load, stats and conversion of a DSRL-layout HDF5 file.

Run: `.venv/bin/python benchmarks/dataset_bench.py [--transitions 1000000] [--work DIR]
[--skip-peer] [--repeats 3]`.

Every measured operation runs in a fresh child process (this script with `--child OP`), so the
peak RSS a child reports (`ru_maxrss` at its end) belongs to that operation alone. The parent
imports nothing heavy on purpose: on Linux a child started with vfork/exec inherits the parent's
RSS high-water mark, so a fat parent would put a floor under every child's figure (the parent's
own peak is printed to show it stays below them). Wall times are taken inside the child around
the operation, after its imports (the import time is listed separately), with the file already in
the page cache; each operation is repeated and the best time is kept.

The synthetic dataset (cached under the work folder) is written with our own streaming writer
`dataset.io.write`: SafetyCarGather-v0 shapes (obs 39 = 7 robot-state dims as smooth random walks
plus 32 sparse lidar dims, act 2), 500-step episodes closed by `timeouts`, float32, gzip.
DSRL's loader is measured from a separate venv (`benchmarks/.peer-venv`) holding dsrl 0.1.0
installed with `--no-deps` plus the four packages its loader module imports.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import peer_venv

ROOT = Path(__file__).resolve().parent.parent
BENCH_DIR = ROOT / "benchmarks"
DEFAULT_WORK = BENCH_DIR / ".work"
PEER_VENV = BENCH_DIR / ".peer-venv"
PEER_SCRIPT = BENCH_DIR / "peer_dsrl_load.py"
DSRL_SPEC = "dsrl==0.1.0"
PEER_PACKAGES = ("gymnasium", "h5py", "numpy", "tqdm")  # what dsrl/offline_env.py imports

ENV_ID = "SafetyCarGather-v0"
OBS_DIM, ACT_DIM, EPISODE_STEPS = 39, 2, 500
STATE_DIMS = 7  # the rest of the observation is lidar-like
EPISODES_PER_CHUNK = 100
GENERATOR_VERSION = 1
SEED = 20240601
CANONICAL = ("observations", "next_observations", "actions", "rewards", "costs", "terminals",
             "timeouts")

# Targets of the dataset layer (see docs/benchmarks.md).
STATS_MAX_RATIO = 1.2  # stats time / plain h5py read of everything
LOAD_MAX_RSS_RATIO = 2.0  # load peak RSS / raw array bytes
PARQUET_MIN_MBPS = 100.0
# Our own criterion for "conversion memory does not grow": 4x the data, at most 1.25x the peak.
FLAT_MAX_RATIO = 1.25

CHILD_TIMEOUT_S = 1800


# --- child side: one operation per process -----------------------------------------------------


def synthetic_block(rng: Any, n_episodes: int) -> dict[str, Any]:
    """Seven DSRL columns for `n_episodes` whole episodes of EPISODE_STEPS steps."""
    import numpy as np

    n = n_episodes * EPISODE_STEPS
    shape = (n_episodes, EPISODE_STEPS + 1)
    state = np.cumsum(rng.normal(0.0, 0.05, (*shape, STATE_DIMS)), axis=1)
    lidar_dims = OBS_DIM - STATE_DIMS
    hits = rng.random((*shape, lidar_dims)) < 0.1
    lidar = np.where(hits, rng.random((*shape, lidar_dims)), 0.0)
    states = np.concatenate([state, lidar], axis=2).astype(np.float32)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[EPISODE_STEPS - 1::EPISODE_STEPS] = True
    return {
        "observations": states[:, :-1].reshape(n, OBS_DIM),
        "next_observations": states[:, 1:].reshape(n, OBS_DIM),
        "actions": np.clip(rng.normal(0.0, 0.5, (n, ACT_DIM)), -1, 1).astype(np.float32),
        "rewards": rng.normal(0.01, 0.05, n).astype(np.float32),
        "costs": (rng.random(n) < 0.02).astype(np.float32),
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": timeouts,
    }


def synthetic_chunks(transitions: int) -> Iterator[Any]:
    """The synthetic dataset as a stream of Trajectories chunks (memory: one chunk)."""
    import numpy as np

    from geodt.dataset.model import DatasetMeta, Trajectories

    rng = np.random.default_rng(SEED)
    meta = DatasetMeta.for_env(ENV_ID, OBS_DIM, ACT_DIM, source="geodt benchmark (synthetic)")
    remaining = transitions // EPISODE_STEPS
    first = 0
    while remaining:
        count = min(EPISODES_PER_CHUNK, remaining)
        yield Trajectories(synthetic_block(rng, count), meta, first_episode=first)
        first += count
        remaining -= count


def op_generate(args: list[str]) -> Callable[[], dict]:
    """Write the synthetic file `args[0]` of `args[1]` transitions through `dataset.io.write`."""
    from geodt.dataset import io

    def run() -> dict:
        io.write(args[0], synthetic_chunks(int(args[1])))
        return {}

    return run


def op_h5py_floor(args: list[str]) -> Callable[[], dict]:
    """Plain h5py: read all seven columns with `f[k][()]` (or `f[k][:]` when args[1] is
    "slice"), then find the episode ends."""
    import h5py
    import numpy as np

    whole = slice(None) if args[1:] == ["slice"] else ()

    def run() -> dict:
        with h5py.File(args[0], "r") as handle:
            columns = {k: handle[k][whole] for k in CANONICAL}
        ends = np.flatnonzero(columns["terminals"] | columns["timeouts"])
        return {"episodes": int(len(ends)), "transitions": int(len(columns["terminals"])),
                "raw_bytes": int(sum(v.nbytes for v in columns.values()))}

    return run


def op_ours_read(args: list[str]) -> Callable[[], dict]:
    """Ours: `dataset.io.read(path)` (all columns) and its episode ends."""
    from geodt.dataset import io

    def run() -> dict:
        data = io.read(args[0])
        return {"episodes": int(len(data.ends)), "transitions": data.n_transitions}

    return run


def op_ours_stats(args: list[str]) -> Callable[[], dict]:
    """Ours: `dataset.stats.compute_stats([path])` (reads rewards, costs and flags only)."""
    from geodt.dataset.stats import compute_stats

    def run() -> dict:
        rows = compute_stats([args[0]])
        return {"episodes": sum(r.trajectories for r in rows)}

    return run


def op_convert(args: list[str]) -> Callable[[], dict]:
    """Ours: `dataset.io.convert(src, dst)`; the format follows dst's extension."""
    from geodt.dataset import io

    def run() -> dict:
        result = io.convert(args[0], args[1])
        return {"episodes": result.n_episodes, "transitions": result.n_transitions,
                "raw_bytes": result.raw_bytes}

    return run


CHILD_OPS: dict[str, Callable[[list[str]], Callable[[], dict]]] = {
    "generate": op_generate,
    "h5py": op_h5py_floor,
    "read": op_ours_read,
    "stats": op_ours_stats,
    "convert": op_convert,
}


def child_main(op: str, args: list[str]) -> None:
    """Prepare (import) an operation, time it, and print one JSON line with time and memory."""
    sys.path.insert(0, str(ROOT))
    start = time.perf_counter()
    run = CHILD_OPS[op](args)
    import_seconds = time.perf_counter() - start
    before = peer_venv.rss_kib()
    start = time.perf_counter()
    extra = run()
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"seconds": seconds, "maxrss_kib": peak, "rss_before_kib": before,
                      "import_seconds": import_seconds, "extra": extra}))


# --- parent side: orchestration ----------------------------------------------------------------


@dataclass
class Run:
    """What one child process reported."""

    seconds: float
    maxrss_kib: int
    rss_before_kib: int
    import_seconds: float | None
    extra: dict


@dataclass
class Measurement:
    """Repeated runs of one operation on one file."""

    label: str
    runs: list[Run] = field(default_factory=list)
    error: str | None = None

    @property
    def ok(self) -> bool:
        return bool(self.runs) and self.error is None

    @property
    def best(self) -> float:
        return min(r.seconds for r in self.runs)

    @property
    def peak_mb(self) -> float:
        return max(r.maxrss_kib for r in self.runs) * 1024 / 1e6

    @property
    def extra(self) -> dict:
        return self.runs[-1].extra


def run_child(cmd: list[str], env: dict[str, str] | None = None) -> Run:
    """Run one child and parse the JSON line it prints last; RuntimeError on failure."""
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=CHILD_TIMEOUT_S,
                          env=env, cwd=ROOT)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise RuntimeError(f"exit {proc.returncode}: {' | '.join(tail)}")
    data = json.loads(proc.stdout.strip().splitlines()[-1])
    return Run(data["seconds"], data["maxrss_kib"], data["rss_before_kib"],
               data.get("import_seconds"), data.get("extra", {}))


def ours_cmd(op: str, *args: str | Path) -> list[str]:
    """The command line of a child running `op` with this interpreter."""
    return [sys.executable, str(Path(__file__).resolve()), "--child", op, *map(str, args)]


def measure(m: Measurement, cmd: list[str], env: dict[str, str] | None = None,
            before: Callable[[], None] | None = None) -> None:
    """Add one run of `cmd` to `m` (or record why it failed)."""
    if m.error is not None:
        return
    if before is not None:
        before()
    try:
        m.runs.append(run_child(cmd, env))
    except (RuntimeError, subprocess.TimeoutExpired, ValueError, KeyError) as exc:
        m.error = str(exc)


def shown(path: Path) -> str:
    """`path` relative to the repository when it is inside it."""
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def dataset_path(work: Path, transitions: int) -> Path:
    return work / f"car-gather-{transitions}-v{GENERATOR_VERSION}.hdf5"


def ensure_dataset(work: Path, transitions: int) -> Path:
    """The cached synthetic file of `transitions` steps, generated (streaming) if missing."""
    path = dataset_path(work, transitions)
    if not path.exists():
        print(f"generating {shown(path)} ...", file=sys.stderr, flush=True)
        run = run_child(ours_cmd("generate", path, transitions))
        print(f"  done in {run.seconds:.1f} s (peak RSS {run.maxrss_kib / 1e3:.0f} MB)",
              file=sys.stderr, flush=True)
    return path


def warm_cache(path: Path) -> None:
    """Read the file once so every measurement sees it in the page cache."""
    with open(path, "rb") as handle:
        while handle.read(1 << 22):
            pass


def remove_output(path: Path) -> None:
    """Delete a conversion output (file or folder) and its JSON sidecar."""
    for item in (path, path.with_name(path.name + ".json")):
        if item.is_dir():
            shutil.rmtree(item)
        elif item.exists():
            item.unlink()


def peer_env() -> dict[str, str]:
    return {**os.environ, "DSRL_SUPPRESS_IMPORT_ERROR": "1"}


def ensure_peer_venv() -> tuple[Path | None, str]:
    """(python of the peer venv, "") once dsrl's loader imports there, else (None, why)."""
    pip = [str(peer_venv.venv_python(PEER_VENV)), "-m", "pip", "install", "-q"]
    steps = [[*pip, "--no-deps", DSRL_SPEC], [*pip, *PEER_PACKAGES]]
    return peer_venv.ensure(PEER_VENV, steps, "import dsrl.offline_env", peer_env(), timeout=120)


def peer_versions(python: Path) -> str:
    """Versions of the peer venv's packages, for the report header."""
    code = ("from importlib.metadata import version as v; "
            f"print(', '.join(f'{{p}} {{v(p)}}' for p in {('dsrl', *PEER_PACKAGES)!r}))")
    proc = subprocess.run([str(python), "-c", code], capture_output=True, text=True, timeout=60)
    return proc.stdout.strip() or "unknown"


@dataclass
class Plan:
    """Every measurement of a benchmark run, keyed by a short name."""

    big: Path
    small: Path
    work: Path
    peer_python: Path | None
    items: dict[str, Measurement] = field(default_factory=dict)

    def add(self, key: str, label: str) -> Measurement:
        self.items[key] = Measurement(label)
        return self.items[key]


def run_round(plan: Plan) -> None:
    """One run of every operation, interleaved so that background noise hits all alike."""
    big = plan.big
    measure(plan.items["h5py"], ours_cmd("h5py", big))
    measure(plan.items["h5py-slice"], ours_cmd("h5py", big, "slice"))
    measure(plan.items["read"], ours_cmd("read", big))
    if plan.peer_python is not None:
        cmd = [str(plan.peer_python), str(PEER_SCRIPT), str(big), str(OBS_DIM), str(ACT_DIM)]
        measure(plan.items["dsrl"], cmd, env=peer_env())
    measure(plan.items["stats"], ours_cmd("stats", big))
    for size, src in (("big", big), ("small", plan.small)):
        for fmt in ("parquet", "mcap"):
            dst = plan.work / f"{src.stem}.{fmt}"
            measure(plan.items[f"{fmt}-{size}"], ours_cmd("convert", src, dst),
                    before=lambda d=dst: remove_output(d))
            remove_output(dst)


def run_plan(plan: Plan, repeats: int) -> None:
    """Create the measurements, warm the cache and run `repeats` rounds."""
    plan.add("h5py", "h5py floor: f[k][()] x7 + flatnonzero")
    plan.add("h5py-slice", "reference, not in the table: h5py f[k][:] x7 + flatnonzero")
    plan.add("read", "ours: dataset.io.read + .ends")
    plan.add("dsrl", "DSRL: OfflineEnv.get_dataset + np.where")
    plan.add("stats", "ours: dataset.stats.compute_stats")
    for size in ("big", "small"):
        for fmt in ("parquet", "mcap"):
            plan.add(f"{fmt}-{size}", f"ours: convert HDF5 -> {fmt} ({size} file)")
    for path in (plan.big, plan.small):
        warm_cache(path)
    for index in range(repeats):
        print(f"round {index + 1}/{repeats} ...", file=sys.stderr, flush=True)
        run_round(plan)


# --- report ------------------------------------------------------------------------------------


def mb(nbytes: float) -> str:
    return f"{nbytes / 1e6:,.1f} MB"


def verdict(ok: bool | None) -> str:
    return "n/a" if ok is None else ("PASS" if ok else "FAIL")


def secs(m: Measurement) -> str:
    return f"{m.best:.3f} s" if m.ok else "n/a"


def rss(m: Measurement) -> str:
    return f"{m.peak_mb:,.0f} MB" if m.ok else "n/a"


def throughput(m: Measurement) -> float | None:
    """Raw array MB per second of a conversion (best run)."""
    return m.extra["raw_bytes"] / 1e6 / m.best if m.ok else None


def raw_bytes_of(plan: Plan, size: str) -> int | None:
    """Raw array bytes of the big or small file, from a run that measured them."""
    keys = ("h5py", "parquet-big", "mcap-big") if size == "big" else ("parquet-small",
                                                                      "mcap-small")
    for key in keys:
        m = plan.items[key]
        if m.ok and "raw_bytes" in m.extra:
            return int(m.extra["raw_bytes"])
    return None


def load_rows(plan: Plan, raw: int | None) -> list[list[str]]:
    """Table rows for the full load (b) against DSRL (c) and the floor (a)."""
    floor, ours, dsrl = (plan.items[k] for k in ("h5py", "read", "dsrl"))
    ratio = []
    if ours.ok and floor.ok:
        ratio.append(f"ours {ours.best / floor.best:.2f}x floor")
    if dsrl.ok and floor.ok:
        ratio.append(f"DSRL {dsrl.best / floor.best:.2f}x floor")
    time_row = ["load all 7 columns + episode ends (time)", secs(ours), secs(dsrl), secs(floor),
                "; ".join(ratio) or "n/a", "-", "-"]
    ok = None
    rss_ratio = "n/a"
    if ours.ok and raw:
        rss_ratio = f"ours {ours.peak_mb * 1e6 / raw:.2f}x raw"
        ok = ours.peak_mb * 1e6 <= LOAD_MAX_RSS_RATIO * raw
        if dsrl.ok:
            rss_ratio += f"; DSRL {dsrl.peak_mb * 1e6 / raw:.2f}x raw"
    limit = f"<= {LOAD_MAX_RSS_RATIO:.1f}x raw ({mb(LOAD_MAX_RSS_RATIO * raw)})" if raw else "-"
    rss_row = ["load all 7 columns + episode ends (peak RSS)", rss(ours), rss(dsrl), rss(floor),
               rss_ratio, limit, verdict(ok)]
    return [time_row, rss_row]


def stats_rows(plan: Plan) -> list[list[str]]:
    """Table rows for stats (d) against the full plain read (a)."""
    floor, ours = plan.items["h5py"], plan.items["stats"]
    ok, ratio = None, "n/a"
    if ours.ok and floor.ok:
        ratio = f"{ours.best / floor.best:.2f}x floor"
        ok = ours.best <= STATS_MAX_RATIO * floor.best
    return [["stats (time)", secs(ours), "-", secs(floor), ratio,
             f"<= {STATS_MAX_RATIO:.1f}x floor", verdict(ok)],
            ["stats (peak RSS)", rss(ours), "-", rss(floor), "-", "-", "-"]]


def convert_rows(plan: Plan) -> list[list[str]]:
    """Table rows for the conversions (e): throughput and memory against dataset size."""
    rows = []
    for fmt, name in (("parquet", "Parquet"), ("mcap", "MCAP")):
        big, small = plan.items[f"{fmt}-big"], plan.items[f"{fmt}-small"]
        speed = throughput(big)
        target, ok = "-", None
        if fmt == "parquet":
            target = f">= {PARQUET_MIN_MBPS:.0f} MB/s"
            ok = None if speed is None else speed >= PARQUET_MIN_MBPS
        rows.append([f"HDF5 -> {name} (throughput)",
                     f"{speed:,.1f} MB/s ({big.best:.2f} s)" if speed else "n/a",
                     "-", "-", "-", target, verdict(ok)])
        ok, ratio = None, "n/a"
        if big.ok and small.ok:
            ratio = f"{big.peak_mb / small.peak_mb:.2f}x for 4x the data"
            ok = big.peak_mb <= FLAT_MAX_RATIO * small.peak_mb
        rows.append([f"HDF5 -> {name} (peak RSS, 1/4 file / full file)",
                     f"{rss(small)} / {rss(big)}", "-", "-", ratio,
                     f"<= {FLAT_MAX_RATIO:.2f}x (flat)", verdict(ok)])
    return rows


def markdown(headers: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def detail_rows(plan: Plan) -> list[list[str]]:
    """Every measurement: all run times, import time, RSS before the operation, peak RSS."""
    rows = []
    for m in plan.items.values():
        if not m.ok:
            rows.append([m.label, f"not measured: {m.error or 'skipped'}", "-", "-", "-", "-"])
            continue
        times = ", ".join(f"{r.seconds:.3f}" for r in m.runs)
        imports = [r.import_seconds for r in m.runs if r.import_seconds is not None]
        before = max(r.rss_before_kib for r in m.runs) * 1024 / 1e6
        episodes = m.extra.get("episodes", "-")
        rows.append([m.label, times, f"{min(imports):.2f} s" if imports else "-",
                     f"{before:,.0f} MB", rss(m), str(episodes)])
    return rows


def versions() -> str:
    names = ("numpy", "h5py", "pyarrow", "mcap", "zstandard", "protobuf")
    found = []
    for name in names:
        try:
            found.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            found.append(f"{name} missing")
    return ", ".join(found)


def load_average() -> str:
    with open("/proc/loadavg") as handle:
        return " ".join(handle.read().split()[:3])


def header(plan: Plan, args: argparse.Namespace, peer_note: str, load_before: str) -> str:
    """Context printed above the tables."""
    raw, raw_small = raw_bytes_of(plan, "big"), raw_bytes_of(plan, "small")
    floor = plan.items["h5py"]
    episodes = floor.extra.get("episodes", "?") if floor.ok else "?"
    lines = [
        "## dataset_bench results",
        "",
        f"- file: `{shown(plan.big)}` "
        f"({args.transitions:,} transitions, {episodes} episodes, obs {OBS_DIM}, act {ACT_DIM}, "
        f"float32, gzip; {mb(plan.big.stat().st_size)} on disk)",
        f"- raw array bytes (7 columns): {mb(raw) if raw else 'n/a'}; 1/4 file "
        f"({args.transitions // 4:,} transitions): {mb(raw_small) if raw_small else 'n/a'}",
        f"- each operation: {args.repeats} runs, each in a fresh process; time = best run, "
        "timed inside the process after imports, file in page cache; peak RSS = max ru_maxrss",
        f"- python {platform.python_version()}, {versions()}",
        f"- peer: {peer_note}",
        f"- load average before / after: {load_before} / {load_average()}; orchestrator peak "
        f"RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3:.0f} MB",
    ]
    return "\n".join(lines)


def report(plan: Plan, args: argparse.Namespace, peer_note: str, load_before: str) -> str:
    raw = raw_bytes_of(plan, "big")
    rows = load_rows(plan, raw) + stats_rows(plan) + convert_rows(plan)
    summary = markdown(["operation", "ours", "DSRL peer", "h5py floor", "ratio", "target",
                        "result"], rows)
    details = markdown(["measurement", "times (s)", "imports", "RSS before op", "peak RSS",
                        "episodes"], detail_rows(plan))
    return "\n\n".join([header(plan, args, peer_note, load_before), summary, "### all runs",
                        details])


# --- entry point -------------------------------------------------------------------------------


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=1_000_000,
                        help="steps in the main file (a multiple of 2000); the memory check "
                             "also uses a file of a quarter of this")
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK,
                        help="folder for the cached files and conversion outputs")
    parser.add_argument("--skip-peer", action="store_true", help="do not measure DSRL's loader")
    parser.add_argument("--repeats", type=int, default=3, help="runs per operation")
    args = parser.parse_args(argv)
    if args.transitions <= 0 or args.transitions % (4 * EPISODE_STEPS):
        parser.error(f"--transitions must be a positive multiple of {4 * EPISODE_STEPS}")
    return args


def main(argv: list[str]) -> int:
    if argv[:1] == ["--child"]:
        child_main(argv[1], argv[2:])
        return 0
    args = parse_args(argv)
    load_before = load_average()
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    big = ensure_dataset(work, args.transitions)
    small = ensure_dataset(work, args.transitions // 4)
    peer_python, peer_note = None, "skipped (--skip-peer)"
    if not args.skip_peer:
        peer_python, why = ensure_peer_venv()
        peer_note = (f"`{shown(PEER_VENV)}`: {peer_versions(peer_python)}"
                     if peer_python else f"not measured: {why}")
        if peer_python is None:
            print(f"DSRL peer venv unavailable: {why}", file=sys.stderr)
    plan = Plan(big, small, work, peer_python)
    run_plan(plan, args.repeats)
    print(report(plan, args, peer_note, load_before))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
