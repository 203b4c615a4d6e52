"""Training throughput: our CDT versus OSRL's CDT, GeoDT versus our CDT, and the sampling share.

    .venv/bin/python benchmarks/train_bench.py [--steps 30] [--batch 64] [--context 20]
        [--skip-peer] [--rounds 2] [--big-steps 4] [--threads 2] [--profile 0]
        [--peer-workers 0]

Everything runs in one invocation on one machine, with the same torch thread count on both
sides, and our and the peer's measurements interleaved round by round so that background load
hits all of them alike:

1. Samples/s of OUR CDT (`train.trainer.Trainer`, model `cdt`) against OSRL's CDT
   (`osrl.algorithms.CDT` + `CDTTrainer.train_one_step`, osrl-lib 0.1.0 in the peer venv
   `benchmarks/.peer-osrl-venv`, run by `peer_osrl_cdt.py`) at the same batch, context and
   width (embed 128, 3 layers, 8 heads). Ours is timed over whole `trainer.train_step()` calls on
   a manifest of real data, so it INCLUDES our data sampling. OSRL is measured twice:
   - end to end: OSRL's own pipeline (`osrl.common.SequenceDataset` + a torch DataLoader at the
     same batch, `--peer-workers` workers) over the same HDF5 files and the same train-split
     episodes, a batch fetched inside every timed step, as OSRL's training script does. The
     target is judged on this figure (both sides with their own data pipeline);
   - model step only: `train_one_step` on random tensors made before timing (data loading
     EXCLUDED), shown next to it and compared with our step minus its sampling seconds.
2. GeoDT's step time against our CDT's at the same batch, (a) at equal context (our CDT at
   `--context`, by default 20, GeoDT's Table 5 context): the geometry modules' overhead, on which
   the target is judged; (b) each at its own Table 5 context and prompt (GeoDT 20/20, CDT 10/0),
   shown next to it: Table 5 gives CDT context 10, half the tokens, which alone makes CDT's step
   much shorter.
3. The share of step time our runs spend sampling (`train_step` returns the sampling seconds).
4. Samples/s at the paper's batch 512 for our CDT and GeoDT (fewer steps). The device is the
   trainer's `auto`: CUDA where present, else the CPU.

The data (generated once, cached under `benchmarks/.work/train/`): SafetyCarRun-v0 and
SafetyCarCircle-v0, 20 random-policy episodes each (`collect.random_policy`), written with
`dataset.io.write` and registered in a training manifest with `entry_for_file`/`upsert_entry`.

Targets: our CDT >= 1.5x OSRL's samples/s (end to end); GeoDT <= 1.3x our CDT's step time (equal
context); sampling < 10% of step time. The report is markdown on stdout (progress on stderr); the
exit status is 0 whatever the outcome.
"""

from __future__ import annotations

import argparse
import cProfile
import io as textio
import json
import os
import platform
import pstats
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import peer_venv

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

BENCH_DIR = ROOT / "benchmarks"
WORK = BENCH_DIR / ".work" / "train"
MANIFEST = WORK / "car.yaml"
PEER_VENV = BENCH_DIR / ".peer-osrl-venv"
PEER_SCRIPT = BENCH_DIR / "peer_osrl_cdt.py"
PEER_SPEC = WORK / "peer_data.json"  # the HDF5 files and train episodes fed to OSRL's pipeline

TASKS = ("SafetyCarRun-v0", "SafetyCarCircle-v0")
EPISODES = 20
DATA_SEED = 7
DATA_VERSION = 1  # bump to regenerate the cached data

WIDTH = {"embed_dim": 128, "n_layers": 3, "n_heads": 8}
PAPER_BATCH = 512

# What osrl.algorithms needs to import, found by trying (osrl-lib 0.1.0 pins torch 1.13 and
# more; the pins are ignored with --no-deps). fsrl is published on PyPI as fast-safe-rl.
# OApackage (osrl.common.dataset's Pareto augmentation) is left out: osrl only warns without it,
# and the peer turns that augmentation off (`augment_percent` 0 instead of the CDT config's 0.2).
PEER_TORCH = "torch==2.13.0"
PEER_NO_DEPS = ("osrl-lib==0.1.0", "fast-safe-rl==0.1.0")
PEER_PACKAGES = ("numpy", "scipy", "gymnasium", "tqdm", "pyyaml", "tensorboard", "wandb",
                 "h5py")  # h5py: reading the HDF5 files for OSRL's own data pipeline

MIN_SPEEDUP_VS_OSRL = 1.5
MAX_GEODT_RATIO = 1.3
MAX_SAMPLING_SHARE = 0.10

SUBPROCESS_TIMEOUT_S = 1800


# --- data -------------------------------------------------------------------------------------


def ensure_data() -> str:
    """The training manifest of the two Car tasks; generated once and cached."""
    stamp = WORK / "data.json"
    wanted = {"version": DATA_VERSION, "tasks": list(TASKS), "episodes": EPISODES,
              "seed": DATA_SEED}
    if MANIFEST.exists() and stamp.exists() and json.loads(stamp.read_text()) == wanted:
        return "cached"
    from collect.random_policy import record_random_episodes
    from dataset import io
    from dataset.manifest import entry_for_file, upsert_entry

    if WORK.exists():
        shutil.rmtree(WORK)
    WORK.mkdir(parents=True)
    started = time.perf_counter()
    for env_id in TASKS:
        print(f"recording {EPISODES} random episodes of {env_id} ...", file=sys.stderr,
              flush=True)
        path = WORK / f"{env_id}.hdf5"
        io.write(path, record_random_episodes(env_id, EPISODES, seed=DATA_SEED))
        upsert_entry(MANIFEST, entry_for_file(path.resolve(),
                                              env_id.removeprefix("Safety").lower()))
    stamp.write_text(json.dumps(wanted))
    return f"generated in {time.perf_counter() - started:.0f} s"


# --- timing -----------------------------------------------------------------------------------


@dataclass
class Timing:
    """Timed steps of one configuration, accumulated over rounds."""

    batch: int
    times: list[float] = field(default_factory=list)
    sampling: list[float] = field(default_factory=list)
    rounds: list[float] = field(default_factory=list)  # samples/s of each round
    model_rounds: list[float] = field(default_factory=list)  # the same, sampling taken out
    error: str | None = None

    def add(self, times: list[float], sampling: list[float] | None = None) -> None:
        self.times += times
        self.sampling += sampling or []
        self.rounds.append(self.batch * len(times) / sum(times))
        self.model_rounds.append(self.batch * len(times) / (sum(times) - sum(sampling or [])))

    @property
    def ok(self) -> bool:
        return bool(self.times) and self.error is None

    @property
    def step_s(self) -> float:
        return sum(self.times) / len(self.times)

    @property
    def median_s(self) -> float:
        return statistics.median(self.times)

    @property
    def samples_per_s(self) -> float:
        return self.batch * len(self.times) / sum(self.times)

    @property
    def sampling_share(self) -> float | None:
        return sum(self.sampling) / sum(self.times) if self.sampling else None

    @property
    def samples_per_s_without_sampling(self) -> float:
        """Samples/s of the model step alone: the sampling seconds taken out."""
        return self.batch * len(self.times) / (sum(self.times) - sum(self.sampling))


@dataclass
class Ours:
    """One of our configurations: its trainer and its timings."""

    label: str
    model: str
    overrides: list[str]
    batch: int
    timing: Timing = field(init=False)
    trainer: Any = None
    describe: str = ""
    context: int = 0

    def __post_init__(self) -> None:
        self.timing = Timing(self.batch)

    def build(self, folder: Path) -> None:
        from train.trainer import Trainer, load_config

        config = load_config(MANIFEST, [f"model.name={self.model}", *self.overrides,
                                        f"train.batch_size={self.batch}"])
        self.trainer = Trainer(MANIFEST, config, folder / self.label.replace(" ", "-"))
        m = config.model.settings
        self.context = m["context"]
        self.describe = (f"context {m['context']}, prompt {config.prompt.length}, embed "
                         f"{m['embed_dim']}, {m['n_layers']} layers, {m['n_heads']} heads, "
                         f"dropout {m['dropout']}")

    def run(self, steps: int, warmup: int) -> None:
        import torch

        cuda = self.trainer.device.type == "cuda"
        for _ in range(warmup):
            self.trainer.train_step()
        times, sampling = [], []
        for _ in range(steps):
            start = time.perf_counter()
            _, seconds = self.trainer.train_step()  # terms come back as floats: synchronized
            if cuda:
                torch.cuda.synchronize()
            times.append(time.perf_counter() - start)
            sampling.append(seconds)
        self.timing.add(times, sampling)


def peer_env(threads: int) -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
            "WANDB_MODE": "disabled"}


def ensure_peer_venv() -> tuple[Path | None, str]:
    """(python of the peer venv, "") once `osrl.algorithms` imports there, else (None, why)."""
    pip = [str(peer_venv.venv_python(PEER_VENV)), "-m", "pip", "install", "-q"]
    steps = [[*pip, PEER_TORCH], [*pip, "--no-deps", *PEER_NO_DEPS], [*pip, *PEER_PACKAGES]]
    return peer_venv.ensure(PEER_VENV, steps, "from osrl.algorithms import CDT, CDTTrainer",
                            peer_env(1))


def ensure_peer_h5py(python: Path) -> str:
    """"" once h5py imports in the peer venv (installed there with its pip if missing: venvs
    built before the end-to-end measurement lack it), else why not."""
    probe = [str(python), "-c", "import h5py"]
    install = [str(python), "-m", "pip", "install", "-q", "h5py"]
    try:
        if subprocess.run(probe, capture_output=True, timeout=120).returncode == 0:
            return ""
        subprocess.run(install, check=True, capture_output=True, text=True,
                       timeout=peer_venv.BUILD_TIMEOUT_S)
        subprocess.run(probe, check=True, capture_output=True, timeout=120)
    except subprocess.CalledProcessError as exc:
        return f"h5py for the peer: `{' '.join(exc.cmd[:5])}` failed: {exc.stderr!s:.200}"
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"h5py for the peer: {exc}"
    return ""


def write_peer_spec(data: Any) -> Path:
    """The data OSRL's pipeline reads: each task's HDF5 file and its train-split episodes (the
    rows our sampler draws from), and the padded state dim."""
    spec = {"state_dim": data.state_dim, "files": [
        {"path": str(task.entry.resolved_path()),
         "episodes": [[int(s), int(n)] for s, n in zip(task.train.starts, task.train.lengths,
                                                       strict=True)]}
        for task in data.tasks]}
    PEER_SPEC.write_text(json.dumps(spec))
    return PEER_SPEC


def run_peer(python: Path, timing: Timing, args: argparse.Namespace, state_dim: int,
             act_dim: int, spec: Path | None = None) -> dict:
    """One peer process: `args.steps` timed OSRL CDT steps, on random tensors or (with `spec`)
    from OSRL's own data pipeline; returns its JSON report."""
    cmd = [str(python), str(PEER_SCRIPT), "--batch", str(args.batch), "--context",
           str(args.context), "--steps", str(args.steps), "--warmup", str(args.warmup),
           "--threads", str(args.threads), "--state-dim", str(state_dim), "--act-dim",
           str(act_dim), "--embed-dim", str(WIDTH["embed_dim"]), "--layers",
           str(WIDTH["n_layers"]), "--heads", str(WIDTH["n_heads"]), "--seed",
           str(len(timing.rounds))]
    if spec is not None:
        cmd += ["--data", str(spec), "--num-workers", str(args.peer_workers)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S,
                          env=peer_env(args.threads), cwd=ROOT)
    if proc.returncode != 0:
        tail = " | ".join((proc.stderr or proc.stdout).strip().splitlines()[-3:])
        raise RuntimeError(f"peer exit {proc.returncode}: {tail}")
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    timing.add(report["times"], report["fetch"] if spec is not None else None)
    return report


def profile_steps(run: Ours, steps: int) -> str:
    """cProfile of `steps` calls of `trainer.train_step()`: the top functions by own time."""
    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(steps):
        run.trainer.train_step()
    profiler.disable()
    out = textio.StringIO()
    stats = pstats.Stats(profiler, stream=out)
    stats.sort_stats("tottime").print_stats(25)
    lines = [line for line in out.getvalue().splitlines() if line.strip()]
    start = next((i for i, line in enumerate(lines) if "ncalls" in line), 0)
    return "\n".join([lines[i] for i in range(start)
                      if "function calls" in lines[i]] + lines[start:])


# --- report -----------------------------------------------------------------------------------


def load() -> str:
    try:
        out = subprocess.run(["uptime"], capture_output=True, text=True, timeout=10).stdout
        return out.strip()
    except OSError:
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}%"


def timing_row(name: str, config: str, t: Timing, sampling: str | None = None) -> list[str]:
    if not t.ok:
        return [name, config, str(t.batch), "-", "-", "-", "-", t.error or "not measured"]
    rounds = ", ".join(f"{r:.0f}" for r in t.rounds)
    return [name, config, str(t.batch), f"{t.step_s:.3f}", f"{t.median_s:.3f}",
            f"{t.samples_per_s:.0f}", sampling or pct(t.sampling_share), rounds]


def verdict(ok: bool | None) -> str:
    return "n/a" if ok is None else ("PASS" if ok else "FAIL")


def ratio_text(value: float | None, rounds: str = "") -> str:
    if value is None:
        return "n/a"
    return f"{value:.2f}x" + (f" (per round: {rounds})" if rounds else "")


def per_round(a: list[float], b: list[float]) -> str:
    return ", ".join(f"{x / y:.2f}" for x, y in zip(a, b, strict=False))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30, help="timed steps per round")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--context", type=int, default=20, help="context of the CDT vs OSRL run")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps before each block")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds")
    parser.add_argument("--big-steps", type=int, default=4, help="timed steps at batch 512")
    parser.add_argument("--threads", type=int, default=2, help="torch threads, both sides")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="also cProfile N train_step calls of our CDT and GeoDT")
    parser.add_argument("--skip-peer", action="store_true", help="do not measure OSRL's CDT")
    parser.add_argument("--peer-workers", type=int, default=0,
                        help="DataLoader workers of OSRL's pipeline (OSRL's default is 8; 0 "
                        "loads in the training process, as ours does)")
    args = parser.parse_args()

    load_before = load()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    data_note = ensure_data()
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)

    osrl_data, osrl_random = Timing(args.batch), Timing(args.batch)
    peer_python, peer_note = None, "skipped (--skip-peer)"
    if not args.skip_peer:
        peer_python, why = ensure_peer_venv()
        if peer_python is None:
            peer_note = f"not measured: {why}"
            print(f"OSRL peer venv unavailable: {why}", file=sys.stderr)
        else:
            osrl_data.error = ensure_peer_h5py(peer_python) or None

    width = [f"model.{k}={v}" for k, v in WIDTH.items()]
    same = [*width, f"model.context={args.context}", "prompt.length=0"]
    cdt_same = Ours(f"our CDT (context {args.context})", "cdt", same, args.batch)
    cdt_t5 = Ours("our CDT (Table 5)", "cdt", width, args.batch)
    geodt_t5 = Ours("GeoDT (Table 5)", "geodt", width, args.batch)
    cdt_big = Ours("our CDT (Table 5)", "cdt", width, PAPER_BATCH)
    geodt_big = Ours("GeoDT (Table 5)", "geodt", width, PAPER_BATCH)
    runs = [cdt_same, cdt_t5, geodt_t5]
    folder = WORK / "runs"
    for run in [*runs, cdt_big, geodt_big]:
        run.build(folder)
    data = cdt_same.trainer.data
    device = cdt_same.trainer.device
    spec = write_peer_spec(data)

    peer_report: dict = {}
    peer_data_report: dict = {}
    for r in range(args.rounds):
        print(f"round {r + 1}/{args.rounds} ...", file=sys.stderr, flush=True)
        cdt_same.run(args.steps, args.warmup)
        for timing, peer_spec in ((osrl_data, spec), (osrl_random, None)):
            if peer_python is None or timing.error is not None:
                continue
            try:
                report = run_peer(peer_python, timing, args, data.state_dim, data.act_dim,
                                  peer_spec)
            except (RuntimeError, subprocess.TimeoutExpired, ValueError, KeyError) as exc:
                timing.error = str(exc)
                print(f"OSRL peer failed: {exc}", file=sys.stderr)
                continue
            if peer_spec is None:
                peer_report = report
            else:
                peer_data_report = report
        cdt_t5.run(args.steps, args.warmup)
        geodt_t5.run(args.steps, args.warmup)
    print(f"batch {PAPER_BATCH} ...", file=sys.stderr, flush=True)
    cdt_big.run(args.big_steps, 1)
    geodt_big.run(args.big_steps, 1)
    profiles = []
    if args.profile > 0:
        print("profiling ...", file=sys.stderr, flush=True)
        for run in (cdt_same, geodt_t5):
            profiles.append((run, profile_steps(run, args.profile)))
    load_after = load()

    report = peer_report or peer_data_report
    if report:
        h5py = peer_data_report.get("h5py")
        peer_note = (f"`{PEER_VENV.relative_to(ROOT)}`: osrl-lib {report['osrl']}, "
                     f"fast-safe-rl {report['fsrl']} (both `--no-deps`), torch "
                     f"{report['torch']}" + (f", h5py {h5py}" if h5py else "") + ", device "
                     f"{report['device']}, {report['threads']} threads, "
                     f"{report['parameters']:,} parameters")
    elif osrl_random.error or osrl_data.error:
        peer_note = f"not measured: {osrl_random.error or osrl_data.error}"
    for timing in (osrl_data, osrl_random):
        if timing.error:
            timing.times.clear()
    ours_params = sum(p.numel() for p in cdt_same.trainer.model.parameters())

    # --- ratios and targets
    ours = cdt_same.timing
    speedup = ours.samples_per_s / osrl_data.samples_per_s if osrl_data.ok else None
    model_speedup = (ours.samples_per_s_without_sampling / osrl_random.samples_per_s
                     if osrl_random.ok else None)
    equal_context = geodt_t5.context == cdt_same.context
    geo_same_ratio = geodt_t5.timing.step_s / cdt_same.timing.step_s
    geo_t5_ratio = geodt_t5.timing.step_s / cdt_t5.timing.step_s
    cdt_context_ratio = cdt_same.timing.step_s / cdt_t5.timing.step_s
    shares = [(run.label, run.timing.sampling_share) for run in runs]
    round_speedup = per_round(ours.rounds, osrl_data.rounds)
    round_model = per_round(ours.model_rounds, osrl_random.rounds)
    round_geo_same = per_round(cdt_same.timing.rounds, geodt_t5.timing.rounds)
    round_geo_t5 = per_round(cdt_t5.timing.rounds, geodt_t5.timing.rounds)
    workers = (f"{args.peer_workers} DataLoader workers" if args.peer_workers
               else "DataLoader with 0 workers (loading in the training process, as ours)")

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    peer_config = (f"context {args.context}, embed {WIDTH['embed_dim']}, {WIDTH['n_layers']} "
                   f"layers, {WIDTH['n_heads']} heads, dropout 0.1")
    lines = [
        "## Training throughput (`benchmarks/train_bench.py`)",
        "",
        f"- machine: nproc {cpus} ({os.cpu_count()} online), {cpu_model()}; Python "
        f"{platform.python_version()}, torch {torch.__version__}, numpy {np.__version__}; "
        f"torch threads {torch.get_num_threads()} (ours) and {args.threads} (OSRL peer); "
        f"device {device}",
        f"- load before: `{load_before}`",
        f"- load after: `{load_after}`",
        f"- data: {', '.join(TASKS)}, {EPISODES} random-policy episodes each "
        f"({sum(t.train.n_steps for t in data.tasks)} train steps; state dim padded to "
        f"{data.state_dim}, act dim {data.act_dim}); {data_note} under "
        f"`{WORK.relative_to(ROOT)}/`",
        f"- OSRL peer: {peer_note}",
        f"- method: {args.rounds} interleaved rounds (our CDT, OSRL CDT with its own data "
        "pipeline, OSRL CDT on random tensors, our CDT Table 5, GeoDT Table 5) of "
        f"{args.steps} timed steps each after {args.warmup} untimed warmup steps per block; "
        f"batch {PAPER_BATCH}: {args.big_steps} timed steps after 1 warmup. samples/s = batch x "
        "steps / seconds of the timed steps.",
        f"- ours: whole `Trainer.train_step()` (sampling from the real data included), "
        f"{ours_params:,} parameters in our CDT (context {args.context}). OSRL end to end: "
        "`next(loader)` + `CDTTrainer.train_one_step` per timed step, the loader being "
        f"`osrl.common.SequenceDataset` (CDT config defaults; Pareto augmentation off: no "
        f"OApackage) in a {workers}, over the same HDF5 files and train-split episodes "
        f"(`{PEER_SPEC.relative_to(ROOT)}`). OSRL model step only: `train_one_step` on random "
        "tensors made before timing (loading excluded); compared with our step minus its "
        "sampling seconds.",
        "",
        f"### Side by side at batch {args.batch}",
        "",
        markdown(["run", "configuration", "batch", "mean step s", "median step s",
                  "samples/s", "sampling share", "samples/s per round"],
                 [timing_row(cdt_same.label, cdt_same.describe, ours),
                  timing_row("OSRL CDT (osrl-lib 0.1.0), own data pipeline", peer_config,
                             osrl_data),
                  timing_row("OSRL CDT (osrl-lib 0.1.0), random tensors", peer_config,
                             osrl_random, "excluded"),
                  timing_row(cdt_t5.label, cdt_t5.describe, cdt_t5.timing),
                  timing_row(geodt_t5.label, geodt_t5.describe, geodt_t5.timing)]),
        "",
        "- the sampling share of the OSRL pipeline row is its batch fetch (`next(loader)` and "
        "the move to the device) over its step time",
        f"- our CDT / OSRL CDT samples/s, end to end, each with its own data pipeline (context "
        f"{args.context}): {ratio_text(speedup, round_speedup)}",
        f"- our CDT / OSRL CDT samples/s, model step only (our sampling seconds taken out; "
        f"OSRL on random tensors): {ratio_text(model_speedup, round_model)}",
        f"- GeoDT (Table 5, context {geodt_t5.context}) / our CDT at context {cdt_same.context} "
        f"step time{' (equal context)' if equal_context else ''}: {geo_same_ratio:.2f}x "
        f"(per round: {round_geo_same})",
        f"- GeoDT / our CDT step time, each at its Table 5 context/prompt (GeoDT "
        f"{geodt_t5.context}, CDT {cdt_t5.context}): {geo_t5_ratio:.2f}x (per round: "
        f"{round_geo_t5}); our CDT alone is {cdt_context_ratio:.2f}x slower at context "
        f"{cdt_same.context} than at {cdt_t5.context}",
        "",
        f"### Paper's batch {PAPER_BATCH} on this machine ({device})",
        "",
        markdown(["run", "configuration", "batch", "mean step s", "median step s",
                  "samples/s", "sampling share", "samples/s per round"],
                 [timing_row(cdt_big.label, cdt_big.describe, cdt_big.timing),
                  timing_row(geodt_big.label, geodt_big.describe, geodt_big.timing)]),
        "",
        f"- GeoDT / our CDT step time at batch {PAPER_BATCH}, each at its Table 5 settings: "
        f"{geodt_big.timing.step_s / cdt_big.timing.step_s:.2f}x",
        "- on a GPU machine the same script reports these figures on CUDA (the trainer's "
        "device `auto` selects CUDA when present)"
        + ("; no GPU was available for this run, so they are CPU figures."
           if device.type == "cpu" else "."),
        "",
        "### Targets",
        "",
        markdown(["target", "measured", "threshold", "result"], [
            [f"our CDT samples/s vs OSRL's, end to end with each side's own data pipeline "
             f"(batch {args.batch}, context {args.context})",
             (f"{speedup:.2f}x" if speedup is not None else "not measured")
             + (f" (model step only: {model_speedup:.2f}x)" if model_speedup is not None
                else ""),
             f">= {MIN_SPEEDUP_VS_OSRL}x",
             verdict(None if speedup is None else speedup >= MIN_SPEEDUP_VS_OSRL)],
            [f"GeoDT step time vs our CDT's at {'equal' if equal_context else 'unequal'} "
             f"context (batch {args.batch}, context {geodt_t5.context} / {cdt_same.context})",
             f"{geo_same_ratio:.2f}x (Table 5 settings, CDT at context {cdt_t5.context}: "
             f"{geo_t5_ratio:.2f}x)", f"<= {MAX_GEODT_RATIO}x",
             verdict(geo_same_ratio <= MAX_GEODT_RATIO) if equal_context else "n/a"],
            *[[f"sampling share of step time, {label}", pct(share),
               f"< {MAX_SAMPLING_SHARE:.0%}", verdict(share < MAX_SAMPLING_SHARE)]
              for label, share in shares],
        ]),
    ]
    for run, text in profiles:
        lines += ["", f"### cProfile: {args.profile} `train_step()` calls of {run.label}, "
                  f"batch {run.batch} (top 25 by own time)", "", "```", text, "```"]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
