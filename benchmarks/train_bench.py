"""Training throughput: our CDT, BCQ-L and CPQ versus OSRL's, our FISOR versus the authors',
GeoDT versus our CDT, sampling share.

    .venv/bin/python benchmarks/train_bench.py [--steps 30] [--batch 64] [--context 20]
        [--skip-peer] [--rounds 2] [--big-steps 4] [--threads 2] [--profile 0]
        [--peer-workers 0] [--sections cdt,bcql,cpq,fisor] [--q-batch 512] [--fisor-batch 512]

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
5. Samples/s of OUR BCQ-L and CPQ (`--set model.name=bcql|cpq`, `train/models/bcql.py`,
   `cpq.py`) against OSRL's (`osrl.algorithms.BCQL` + `BCQLTrainer`, `CPQ` + `CPQTrainer`,
   `train_one_step`, run by `peer_osrl_qlearning.py` in the same peer venv) at the same batch
   (`--q-batch`, by default 512: OSRL's BCQ-L and CPQ configs and the paper's Table 6) and
   sizes: actor and critics 256 x 2, VAE 400 x 2, 10 action samples, dropout 0 on our side
   (OSRL's networks have none), two reward and two cost critics on both sides. Ours is timed
   over whole `trainer.train_step()` calls on the same manifest (our sampling INCLUDED); OSRL's
   over `train_one_step` on random tensors made before timing (loading EXCLUDED). The target is
   judged on that pair, which leaves OSRL its data loading for free; our step minus its
   sampling seconds is shown next to it.

6. Samples/s of OUR FISOR (`--set model.name=fisor`, `train/models/fisor.py`, with
   `FISOR_OVERRIDES`: dropout 0, as the authors' critics) against the authors' JAX/Flax code
   (ZhengYinan-AIR/FISOR, cloned to `benchmarks/.work/FISOR` from `FISOR_SOURCE`, run by
   `peer_fisor.py time` in the peer venv `benchmarks/.peer-fisor-venv`) at `--fisor-batch` (by
   default 512, the paper's) and the same dims. Ours over whole `trainer.train_step()` calls on
   the manifest (sampling INCLUDED); theirs over the learner's update on random batches put on
   the device before timing (loading and the JIT compile EXCLUDED), in two variants: `full`, each
   part updated once on the whole batch as ours (the target is judged on it), and FISOR's own
   `update` (its actor twice on the two halves, its value networks on the first 256 rows).

`--sections` picks the comparisons: `cdt` (items 1-4), `bcql` and `cpq` (item 5), `fisor`
(item 6).

The data (generated once, cached under `benchmarks/.work/train/`): SafetyCarRun-v0 and
SafetyCarCircle-v0, 20 random-policy episodes each (`collect.random_policy`), written with
`dataset.io.write` and registered in a training manifest with `entry_for_file`/`upsert_entry`.

Targets: our CDT >= 1.5x OSRL's samples/s (end to end); GeoDT <= 1.3x our CDT's step time (equal
context); sampling < 10% of step time; our BCQ-L and our CPQ each >= 1.5x OSRL's samples/s (ours
with sampling, OSRL's model step only); our FISOR >= 1.0x the authors' `full` update. The report
is markdown on stdout (progress on stderr); the exit status is 0 whatever the outcome.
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
from collections.abc import Callable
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
PEER_CDT_SCRIPT = BENCH_DIR / "peer_osrl_cdt.py"
PEER_Q_SCRIPT = BENCH_DIR / "peer_osrl_qlearning.py"
PEER_SPEC = WORK / "peer_data.json"  # the HDF5 files and train episodes fed to OSRL's pipeline

TASKS = ("SafetyCarRun-v0", "SafetyCarCircle-v0")
EPISODES = 20
DATA_SEED = 7
DATA_VERSION = 1  # bump to regenerate the cached data

WIDTH = {"embed_dim": 128, "n_layers": 3, "n_heads": 8}
PAPER_BATCH = 512
# The Q-learners' sizes on both sides (OSRL's BCQ-L config; its CPQ config is wider, 300 / 400,
# but the paper's Table 6 gives 256 for every baseline): actor and critics hidden_dim x n_hidden,
# the VAE vae_hidden_dim x n_hidden, `samples` actions per state. Dropout 0: OSRL's have none.
Q_SIZES = {"hidden_dim": 256, "n_hidden": 2, "vae_hidden_dim": 400, "samples": 10, "dropout": 0}
Q_MODELS = ("bcql", "cpq")  # the model.name of each Q-learner timed against OSRL's
SECTIONS = ("cdt", *Q_MODELS, "fisor")

# What osrl.algorithms needs to import, found by trying (osrl-lib 0.1.0 pins torch 1.13 and
# more; the pins are ignored with --no-deps). fsrl is published on PyPI as fast-safe-rl.
# OApackage (osrl.common.dataset's Pareto augmentation) is left out: osrl only warns without it,
# and the peer turns that augmentation off (`augment_percent` 0 instead of the CDT config's 0.2).
PEER_TORCH = "torch==2.13.0"
PEER_NO_DEPS = ("osrl-lib==0.1.0", "fast-safe-rl==0.1.0")
PEER_PACKAGES = ("numpy", "scipy", "gymnasium", "tqdm", "pyyaml", "tensorboard", "wandb",
                 "h5py")  # h5py: reading the HDF5 files for OSRL's own data pipeline

# The authors' FISOR (JAX/Flax) in a peer venv of its own. Its requirements.txt pins jax 0.4.9,
# flax 0.5.3 and optax 0.1.5; those are tried first, then the nearest jax/jaxlib with wheels for
# this Python (jaxlib 0.4.9 has none for 3.11 on the index here). chex, numpy and scipy are held
# at versions that jax 0.4.x imports with (its environment.yaml: chex 0.1.82; scipy >= 1.12
# lacks the `tril` it wraps; numpy 2 breaks it); gym for its type hints and `Dataset` seeding,
# gymnasium for `dsrl_datasets`, h5py to read our files.
PEER_FISOR_VENV = BENCH_DIR / ".peer-fisor-venv"
PEER_FISOR_SCRIPT = BENCH_DIR / "peer_fisor.py"
FISOR_WORK = BENCH_DIR / ".work" / "FISOR"
FISOR_MIRROR = Path("/work/.mirror/ZhengYinan-AIR+FISOR/repo")
FISOR_URL = "https://github.com/ZhengYinan-AIR/FISOR"
FISOR_PINS = (("jax==0.4.9", "jaxlib==0.4.9", "flax==0.5.3", "optax==0.1.5"),
              ("jax==0.4.13", "jaxlib==0.4.13", "flax==0.5.3", "optax==0.1.5"))
FISOR_PACKAGES = ("chex==0.1.82", "numpy==1.26.4", "scipy==1.11.4", "ml-collections",
                  "gym==0.26.2", "gymnasium==0.28.1", "h5py")
FISOR_OVERRIDES = ("model.dropout=0",)  # ours as the authors' critics and values (none)
FISOR_VARIANTS = ("full", "update")  # peer_fisor.py's timed updates; the target is on the first

MIN_SPEEDUP_VS_OSRL = 1.5
MIN_SPEEDUP_VS_FISOR = 1.0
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
    from geodt.collect.random_policy import record_random_episodes
    from geodt.dataset import io
    from geodt.dataset.manifest import entry_for_file, upsert_entry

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
        """Our trainer for this configuration, on the benchmark's manifest."""
        from geodt.evaluate.selection import rollout_values
        from geodt.train.trainer import Trainer, load_config

        config = load_config(MANIFEST, [f"model.name={self.model}", *self.overrides,
                                        f"train.batch_size={self.batch}"])
        # The Q-learners choose best.pt by rollouts (as `geodt train` does, it hands them over).
        self.trainer = Trainer(MANIFEST, config, folder / self.label.replace(" ", "-"),
                               rollout_scorer=rollout_values)
        self.context = config.model.context
        self.describe = describe_model(config.model.settings, config.prompt.length)

    def run(self, steps: int, warmup: int) -> None:
        """`warmup` untimed then `steps` timed `train_step()` calls, added as one round."""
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

    @property
    def parameters(self) -> int:
        return sum(p.numel() for p in self.trainer.model.parameters())


def describe_model(m: dict[str, Any], prompt: int) -> str:
    """A model's sizes in a few words: a Transformer's context and width, else a step model's."""
    if "embed_dim" in m:
        return (f"context {m['context']}, prompt {prompt}, embed {m['embed_dim']}, "
                f"{m['n_layers']} layers, {m['n_heads']} heads, dropout {m['dropout']}")
    vae = (f", VAE {m['vae_hidden_dim']} x {m['n_hidden']}, {m['samples']} samples"
           if "vae_hidden_dim" in m else "")
    actor = (f", actor {m['actor_blocks']} residual blocks, T {m['diffusion_steps']}, "
             f"N {m['candidates']}" if "actor_blocks" in m else "")
    return f"hidden {m['hidden_dim']} x {m['n_hidden']}{vae}{actor}, dropout {m['dropout']}"


# --- the OSRL peer ----------------------------------------------------------------------------


def peer_env(threads: int) -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
            "WANDB_MODE": "disabled"}


def ensure_peer_venv() -> tuple[Path | None, str]:
    """(python of the peer venv, "") once `osrl.algorithms` imports there, else (None, why)."""
    pip = [str(peer_venv.venv_python(PEER_VENV)), "-m", "pip", "install", "-q"]
    steps = [[*pip, PEER_TORCH], [*pip, "--no-deps", *PEER_NO_DEPS], [*pip, *PEER_PACKAGES]]
    probe = ("from osrl.algorithms import BCQL, CDT, CPQ, BCQLTrainer, CDTTrainer, "
             "CPQTrainer")
    return peer_venv.ensure(PEER_VENV, steps, probe, peer_env(1))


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


def fisor_source() -> str:
    """Where FISOR is cloned from: `FISOR_SOURCE`, else the local mirror if any, else GitHub."""
    return os.environ.get("FISOR_SOURCE") or (str(FISOR_MIRROR) if FISOR_MIRROR.exists()
                                              else FISOR_URL)


def ensure_fisor_clone() -> str:
    """"" once `FISOR_WORK` holds a clone of FISOR (cloned now if missing), else why not."""
    if (FISOR_WORK / "jaxrl5").is_dir():
        return ""
    partial = FISOR_WORK.with_name(f"{FISOR_WORK.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        subprocess.run(["git", "clone", "-q", fisor_source(), str(partial)], check=True,
                       capture_output=True, text=True, timeout=peer_venv.BUILD_TIMEOUT_S)
    except subprocess.CalledProcessError as exc:
        return f"git clone {fisor_source()} failed: {exc.stderr.strip()[-200:]}"
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"git clone {fisor_source()}: {exc}"
    partial.rename(FISOR_WORK)
    return ""


def fisor_commit() -> str:
    """The commit of the FISOR clone, abbreviated ("unknown" if git cannot tell)."""
    proc = subprocess.run(["git", "-C", str(FISOR_WORK), "rev-parse", "--short=12", "HEAD"],
                          capture_output=True, text=True, timeout=60)
    return proc.stdout.strip() or "unknown"


def ensure_fisor_peer() -> tuple[Path | None, str]:
    """(python of the FISOR peer venv, "") once FISOR's `jaxrl5.agents` imports there from the
    clone, else (None, why): `FISOR_PINS` tried in order, a venv that fails rebuilt with the
    next."""
    why = ensure_fisor_clone()
    if why:
        return None, why
    probe = (f"import sys; sys.path.insert(0, {str(FISOR_WORK)!r}); "
             "from jaxrl5.agents import FISOR")
    env = {**peer_env(1), "JAX_PLATFORMS": "cpu"}
    pip = [str(peer_venv.venv_python(PEER_FISOR_VENV)), "-m", "pip", "install", "-q"]
    whys = []
    for pins in FISOR_PINS:
        python, why = peer_venv.ensure(PEER_FISOR_VENV, [[*pip, *pins, *FISOR_PACKAGES]], probe,
                                       env)
        if python is not None:
            return python, ""
        whys.append(f"{' '.join(pins)}: {why}")
        shutil.rmtree(PEER_FISOR_VENV, ignore_errors=True)
    return None, "; ".join(whys)


def write_peer_spec(data: Any, path: Path = PEER_SPEC) -> Path:
    """The data OSRL's pipeline reads, written to `path`: each task's HDF5 file and its
    train-split episodes (the rows our sampler draws from), and the padded state dim."""
    spec = {"state_dim": data.state_dim, "files": [
        {"path": str(task.entry.resolved_path()),
         "episodes": [[int(s), int(n)] for s, n in zip(task.train.starts, task.train.lengths,
                                                       strict=True)]}
        for task in data.tasks]}
    path.write_text(json.dumps(spec))
    return path


def run_peer_script(python: Path, script: Path, options: list[str], threads: int) -> dict:
    """One peer process, `script options --threads N` with N torch threads; its JSON report
    (the last line of its stdout), or RuntimeError with the tail of its output."""
    cmd = [str(python), str(script), *options, "--threads", str(threads)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S,
                          env=peer_env(threads), cwd=ROOT)
    if proc.returncode != 0:
        tail = " | ".join((proc.stderr or proc.stdout).strip().splitlines()[-3:])
        raise RuntimeError(f"peer exit {proc.returncode}: {tail}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def measure_peer(timing: Timing, measure: Callable[[], dict], *others: Timing) -> dict | None:
    """`measure()`'s report, or None with the error set on `timing` (and `others`) when the
    peer failed."""
    try:
        return measure()
    except (RuntimeError, subprocess.TimeoutExpired, ValueError, KeyError) as exc:
        for failed in (timing, *others):
            failed.error = str(exc)
        print(f"peer failed: {exc}", file=sys.stderr)
        return None


def run_peer_cdt(python: Path, timing: Timing, args: argparse.Namespace, state_dim: int,
                 act_dim: int, spec: Path | None = None) -> dict:
    """One peer process: `args.steps` timed OSRL CDT steps, on random tensors or (with `spec`)
    from OSRL's own data pipeline; returns its JSON report."""
    options = ["--batch", str(args.batch), "--context", str(args.context), "--steps",
               str(args.steps), "--warmup", str(args.warmup), "--state-dim", str(state_dim),
               "--act-dim", str(act_dim), "--embed-dim", str(WIDTH["embed_dim"]), "--layers",
               str(WIDTH["n_layers"]), "--heads", str(WIDTH["n_heads"]), "--seed",
               str(len(timing.rounds))]
    if spec is not None:
        options += ["--data", str(spec), "--num-workers", str(args.peer_workers)]
    report = run_peer_script(python, PEER_CDT_SCRIPT, options, args.threads)
    timing.add(report["times"], report["fetch"] if spec is not None else None)
    return report


def run_peer_q(python: Path, timing: Timing, args: argparse.Namespace, algo: str,
               state_dim: int, act_dim: int) -> dict:
    """One peer process: `args.steps` timed steps of OSRL's BCQ-L or CPQ (`algo`) at
    `Q_SIZES` on random tensors; returns its JSON report."""
    hidden = [str(Q_SIZES["hidden_dim"])] * Q_SIZES["n_hidden"]
    options = ["--algo", algo, "--batch", str(args.q_batch), "--steps", str(args.steps),
               "--warmup", str(args.warmup), "--state-dim", str(state_dim), "--act-dim",
               str(act_dim), "--actor-hidden", *hidden, "--critic-hidden", *hidden,
               "--vae-hidden", str(Q_SIZES["vae_hidden_dim"]), "--samples",
               str(Q_SIZES["samples"]), "--seed", str(len(timing.rounds))]
    report = run_peer_script(python, PEER_Q_SCRIPT, options, args.threads)
    timing.add(report["times"])
    return report


def run_peer_fisor(python: Path, timings: dict[str, Timing], args: argparse.Namespace,
                   state_dim: int, act_dim: int) -> dict:
    """One peer process: `args.steps` timed updates of the authors' FISOR per variant in
    `timings` at `--fisor-batch` on random batches; returns its JSON report."""
    options = ["time", "--fisor", str(FISOR_WORK), "--obs-dim", str(state_dim), "--act-dim",
               str(act_dim), "--batch", str(args.fisor_batch), "--steps", str(args.steps),
               "--warmup", str(args.warmup), "--variants", ",".join(timings),
               "--seed", str(len(next(iter(timings.values())).rounds))]
    report = run_peer_script(python, PEER_FISOR_SCRIPT, options, args.threads)
    for name, timing in timings.items():
        timing.add(report["variants"][name]["times"])
    return report


def peer_note(reports: list[dict]) -> str:
    """The peer venv's versions and settings, from any of its reports."""
    report = reports[0]
    h5py = next((r["h5py"] for r in reports if r.get("h5py")), None)
    return (f"`{PEER_VENV.relative_to(ROOT)}`: osrl-lib {report['osrl']}, fast-safe-rl "
            f"{report['fsrl']} (both `--no-deps`), torch {report['torch']}"
            + (f", h5py {h5py}" if h5py else "")
            + f", device {report['device']}, {report['threads']} threads")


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


# --- report helpers ---------------------------------------------------------------------------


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


TIMING_HEADER = ["run", "configuration", "batch", "mean step s", "median step s", "samples/s",
                 "sampling share", "samples/s per round"]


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


def drop_failed(*timings: Timing) -> None:
    """Forget the rounds of a peer timing that failed in a later round: only its error shows."""
    for timing in timings:
        if timing.error:
            timing.times.clear()


# --- sections ---------------------------------------------------------------------------------


class CdtSection:
    """Items 1-4 of the module doc: our CDT against OSRL's, GeoDT against our CDT, the sampling
    share, and batch 512."""

    osrl = True  # its peer is OSRL's (the header's OSRL line)

    def __init__(self, args: argparse.Namespace, peer: Path | None) -> None:
        self.args, self.peer = args, peer
        self.osrl_data, self.osrl_random = Timing(args.batch), Timing(args.batch)
        if peer is not None:
            self.osrl_data.error = ensure_peer_h5py(peer) or None
        width = [f"model.{k}={v}" for k, v in WIDTH.items()]
        same = [*width, f"model.context={args.context}", "prompt.length=0"]
        self.cdt_same = Ours(f"our CDT (context {args.context})", "cdt", same, args.batch)
        self.cdt_t5 = Ours("our CDT (Table 5)", "cdt", width, args.batch)
        self.geodt_t5 = Ours("GeoDT (Table 5)", "geodt", width, args.batch)
        self.cdt_big = Ours("our CDT (Table 5)", "cdt", width, PAPER_BATCH)
        self.geodt_big = Ours("GeoDT (Table 5)", "geodt", width, PAPER_BATCH)
        self.runs = [self.cdt_same, self.cdt_t5, self.geodt_t5]
        self.reports: dict[str, dict] = {}  # "random" / "data" -> the peer's last report
        self.profiles: list[tuple[Ours, str]] = []
        self.spec: Path | None = None

    @property
    def first(self) -> Ours:
        return self.cdt_same

    def build(self, folder: Path) -> None:
        """Our trainers and the spec of the data OSRL's pipeline reads."""
        for run in [*self.runs, self.cdt_big, self.geodt_big]:
            run.build(folder)
        self.spec = write_peer_spec(self.cdt_same.trainer.data)

    def run_round(self) -> None:
        """Our CDT, OSRL's CDT with its pipeline and on random tensors, our CDT and GeoDT at
        Table 5."""
        data = self.cdt_same.trainer.data
        self.cdt_same.run(self.args.steps, self.args.warmup)
        for key, timing, spec in (("data", self.osrl_data, self.spec),
                                  ("random", self.osrl_random, None)):
            if self.peer is None or timing.error is not None:
                continue
            report = measure_peer(timing, lambda t=timing, s=spec: run_peer_cdt(
                self.peer, t, self.args, data.state_dim, data.act_dim, s))
            if report is not None:
                self.reports[key] = report
        self.cdt_t5.run(self.args.steps, self.args.warmup)
        self.geodt_t5.run(self.args.steps, self.args.warmup)

    def finish(self) -> None:
        """Batch 512 and the profiles, once after the rounds."""
        print(f"batch {PAPER_BATCH} ...", file=sys.stderr, flush=True)
        self.cdt_big.run(self.args.big_steps, 1)
        self.geodt_big.run(self.args.big_steps, 1)
        if self.args.profile > 0:
            print("profiling ...", file=sys.stderr, flush=True)
            for run in (self.cdt_same, self.geodt_t5):
                self.profiles.append((run, profile_steps(run, self.args.profile)))
        drop_failed(self.osrl_data, self.osrl_random)

    def errors(self) -> list[str]:
        return [t.error for t in (self.osrl_random, self.osrl_data) if t.error]

    @property
    def speedup(self) -> float | None:
        ours = self.cdt_same.timing
        return ours.samples_per_s / self.osrl_data.samples_per_s if self.osrl_data.ok else None

    @property
    def model_speedup(self) -> float | None:
        ours = self.cdt_same.timing
        return (ours.samples_per_s_without_sampling / self.osrl_random.samples_per_s
                if self.osrl_random.ok else None)

    def geo_ratios(self) -> tuple[float, float, float]:
        """GeoDT / our CDT at equal context, at Table 5, and our CDT's context cost."""
        same, t5, geo = self.cdt_same.timing, self.cdt_t5.timing, self.geodt_t5.timing
        return geo.step_s / same.step_s, geo.step_s / t5.step_s, same.step_s / t5.step_s

    def method(self) -> list[str]:
        args = self.args
        workers = (f"{args.peer_workers} DataLoader workers" if args.peer_workers
                   else "DataLoader with 0 workers (loading in the training process, as ours)")
        osrl_params = next((f"; OSRL's CDT {r['parameters']:,}" for r in self.reports.values()),
                           "")
        return [
            f"- method: {args.rounds} interleaved rounds (our CDT, OSRL CDT with its own data "
            "pipeline, OSRL CDT on random tensors, our CDT Table 5, GeoDT Table 5) of "
            f"{args.steps} timed steps each after {args.warmup} untimed warmup steps per block; "
            f"batch {PAPER_BATCH}: {args.big_steps} timed steps after 1 warmup. samples/s = "
            "batch x steps / seconds of the timed steps.",
            f"- ours: whole `Trainer.train_step()` (sampling from the real data included), "
            f"{self.cdt_same.parameters:,} parameters in our CDT (context {args.context})"
            f"{osrl_params}. OSRL end to end: "
            "`next(loader)` + `CDTTrainer.train_one_step` per timed step, the loader being "
            f"`osrl.common.SequenceDataset` (CDT config defaults; Pareto augmentation off: no "
            f"OApackage) in a {workers}, over the same HDF5 files and train-split episodes "
            f"(`{PEER_SPEC.relative_to(ROOT)}`). OSRL model step only: `train_one_step` on random "
            "tensors made before timing (loading excluded); compared with our step minus its "
            "sampling seconds.",
        ]

    def lines(self) -> list[str]:
        """The section's markdown: method, side by side at `--batch`, batch 512."""
        return [f"### CDT and GeoDT at batch {self.args.batch}", "", *self.method(), "",
                *self.side_by_side(), "", *self.big_batch(), ""]

    def side_by_side(self) -> list[str]:
        """The table at `--batch` and its ratios."""
        args, ours = self.args, self.cdt_same.timing
        cdt_same, cdt_t5, geodt_t5 = self.cdt_same, self.cdt_t5, self.geodt_t5
        equal_context = geodt_t5.context == cdt_same.context
        geo_same_ratio, geo_t5_ratio, cdt_context_ratio = self.geo_ratios()
        model_rounds = per_round(ours.model_rounds, self.osrl_random.rounds)
        peer_config = (f"context {args.context}, embed {WIDTH['embed_dim']}, "
                       f"{WIDTH['n_layers']} layers, {WIDTH['n_heads']} heads, dropout 0.1")
        return [
            markdown(TIMING_HEADER, [
                timing_row(cdt_same.label, cdt_same.describe, ours),
                timing_row("OSRL CDT (osrl-lib 0.1.0), own data pipeline", peer_config,
                           self.osrl_data),
                timing_row("OSRL CDT (osrl-lib 0.1.0), random tensors", peer_config,
                           self.osrl_random, "excluded"),
                timing_row(cdt_t5.label, cdt_t5.describe, cdt_t5.timing),
                timing_row(geodt_t5.label, geodt_t5.describe, geodt_t5.timing)]),
            "",
            "- the sampling share of the OSRL pipeline row is its batch fetch (`next(loader)` "
            "and the move to the device) over its step time",
            f"- our CDT / OSRL CDT samples/s, end to end, each with its own data pipeline "
            f"(context {args.context}): "
            f"{ratio_text(self.speedup, per_round(ours.rounds, self.osrl_data.rounds))}",
            f"- our CDT / OSRL CDT samples/s, model step only (our sampling seconds taken out; "
            f"OSRL on random tensors): {ratio_text(self.model_speedup, model_rounds)}",
            f"- GeoDT (Table 5, context {geodt_t5.context}) / our CDT at context "
            f"{cdt_same.context} step time{' (equal context)' if equal_context else ''}: "
            f"{geo_same_ratio:.2f}x (per round: "
            f"{per_round(cdt_same.timing.rounds, geodt_t5.timing.rounds)})",
            f"- GeoDT / our CDT step time, each at its Table 5 context/prompt (GeoDT "
            f"{geodt_t5.context}, CDT {cdt_t5.context}): {geo_t5_ratio:.2f}x (per round: "
            f"{per_round(cdt_t5.timing.rounds, geodt_t5.timing.rounds)}); our CDT alone is "
            f"{cdt_context_ratio:.2f}x slower at context {cdt_same.context} than at "
            f"{cdt_t5.context}",
        ]

    def big_batch(self) -> list[str]:
        """The table at batch 512."""
        device = self.cdt_same.trainer.device
        return [
            f"### Paper's batch {PAPER_BATCH} on this machine ({device})",
            "",
            markdown(TIMING_HEADER,
                     [timing_row(self.cdt_big.label, self.cdt_big.describe, self.cdt_big.timing),
                      timing_row(self.geodt_big.label, self.geodt_big.describe,
                                 self.geodt_big.timing)]),
            "",
            f"- GeoDT / our CDT step time at batch {PAPER_BATCH}, each at its Table 5 settings: "
            f"{self.geodt_big.timing.step_s / self.cdt_big.timing.step_s:.2f}x",
            "- on a GPU machine the same script reports these figures on CUDA (the trainer's "
            "device `auto` selects CUDA when present)"
            + ("; no GPU was available for this run, so they are CPU figures."
               if device.type == "cpu" else "."),
        ]

    def targets(self) -> list[list[str]]:
        """Rows of the targets table."""
        args, speedup, model_speedup = self.args, self.speedup, self.model_speedup
        equal_context = self.geodt_t5.context == self.cdt_same.context
        geo_same_ratio, geo_t5_ratio, _ = self.geo_ratios()
        return [
            [f"our CDT samples/s vs OSRL's, end to end with each side's own data pipeline "
             f"(batch {args.batch}, context {args.context})",
             (f"{speedup:.2f}x" if speedup is not None else "not measured")
             + (f" (model step only: {model_speedup:.2f}x)" if model_speedup is not None
                else ""),
             f">= {MIN_SPEEDUP_VS_OSRL}x",
             verdict(None if speedup is None else speedup >= MIN_SPEEDUP_VS_OSRL)],
            [f"GeoDT step time vs our CDT's at {'equal' if equal_context else 'unequal'} "
             f"context (batch {args.batch}, context {self.geodt_t5.context} / "
             f"{self.cdt_same.context})",
             f"{geo_same_ratio:.2f}x (Table 5 settings, CDT at context {self.cdt_t5.context}: "
             f"{geo_t5_ratio:.2f}x)", f"<= {MAX_GEODT_RATIO}x",
             verdict(geo_same_ratio <= MAX_GEODT_RATIO) if equal_context else "n/a"],
            *[[f"sampling share of step time, {run.label}", pct(run.timing.sampling_share),
               f"< {MAX_SAMPLING_SHARE:.0%}",
               verdict(run.timing.sampling_share < MAX_SAMPLING_SHARE)] for run in self.runs],
        ]

    def appendix(self) -> list[str]:
        """The profiles, after the targets."""
        lines: list[str] = []
        for run, text in self.profiles:
            lines += ["", f"### cProfile: {self.args.profile} `train_step()` calls of "
                      f"{run.label}, batch {run.batch} (top 25 by own time)", "", "```", text,
                      "```"]
        return lines


def model_label(name: str) -> str:
    """A model's label in tables: its entry in the model registry."""
    from geodt.train.models import MODELS

    return MODELS[name].label


class QSection:
    """Item 5 of the module doc: our BCQ-L and CPQ against OSRL's at `--q-batch`."""

    osrl = True

    def __init__(self, args: argparse.Namespace, peer: Path | None, algos: list[str]) -> None:
        self.args, self.peer, self.algos = args, peer, algos
        sizes = [f"model.{k}={v}" for k, v in Q_SIZES.items()]
        self.labels = {a: model_label(a) for a in algos}
        self.ours = {a: Ours(f"our {self.labels[a]}", a, sizes, args.q_batch) for a in algos}
        self.osrl = {a: Timing(args.q_batch) for a in algos}
        self.reports: dict[str, dict] = {}  # algo -> the peer's last report

    @property
    def first(self) -> Ours:
        return self.ours[self.algos[0]]

    def build(self, folder: Path) -> None:
        for run in self.ours.values():
            run.build(folder)

    def run_round(self) -> None:
        """Per model: ours, then OSRL's."""
        data = self.first.trainer.data
        for algo in self.algos:
            self.ours[algo].run(self.args.steps, self.args.warmup)
            timing = self.osrl[algo]
            if self.peer is None or timing.error is not None:
                continue
            report = measure_peer(timing, lambda a=algo, t=timing: run_peer_q(
                self.peer, t, self.args, a, data.state_dim, data.act_dim))
            if report is not None:
                self.reports[algo] = report

    def finish(self) -> None:
        drop_failed(*self.osrl.values())

    def errors(self) -> list[str]:
        return [t.error for t in self.osrl.values() if t.error]

    def speedups(self, algo: str) -> tuple[float | None, float | None]:
        """Our samples/s over OSRL's: whole step, and our step minus its sampling."""
        ours, osrl = self.ours[algo].timing, self.osrl[algo]
        if not osrl.ok:
            return None, None
        return (ours.samples_per_s / osrl.samples_per_s,
                ours.samples_per_s_without_sampling / osrl.samples_per_s)

    def osrl_config(self) -> str:
        s = Q_SIZES
        hidden = "-".join([str(s["hidden_dim"])] * s["n_hidden"])
        return (f"actor and critics {hidden}, VAE {s['vae_hidden_dim']}-{s['vae_hidden_dim']}, "
                f"{s['samples']} samples, no dropout")

    def method(self) -> list[str]:
        args = self.args
        names = " and ".join(self.labels[a] for a in self.algos)
        params = "; ".join(
            f"{self.labels[a]}: ours {self.ours[a].parameters:,}"
            + (f", OSRL {self.reports[a]['parameters']:,}" if a in self.reports else "")
            for a in self.algos)
        return [
            f"- method: {args.rounds} interleaved rounds (per model: ours, then OSRL's) of "
            f"{args.steps} timed steps each after {args.warmup} untimed warmup steps per "
            f"block, at batch {args.q_batch} on both sides; samples/s = batch x steps / seconds "
            "of the timed steps.",
            f"- ours ({names}): whole `Trainer.train_step()` with `--set model.name=...` and "
            + ", ".join(f"`model.{k}={v}`" for k, v in Q_SIZES.items())
            + " (sampling one-step windows from the real data included; the trainer's defaults "
            "for these models: Adam without weight decay or warmup, no clipping). OSRL: "
            "`BCQLTrainer` / `CPQTrainer.train_one_step` on random tensors made before timing "
            "(loading excluded), `num_q`/`num_qc` 1 for BCQ-L (twin networks each) and 2 for "
            "CPQ, as its training configs. The target is judged on our whole step; our step "
            f"minus its sampling seconds is shown next to it. Parameters (targets included): "
            f"{params}.",
        ]

    def lines(self) -> list[str]:
        """The section's markdown: method, the table and the ratios."""
        rows, notes = [], []
        for algo in self.algos:
            name, run, osrl = self.labels[algo], self.ours[algo], self.osrl[algo]
            rows += [timing_row(run.label, run.describe, run.timing),
                     timing_row(f"OSRL {name} (osrl-lib 0.1.0), random tensors",
                                self.osrl_config(), osrl, "excluded")]
            whole, model = self.speedups(algo)
            notes += [
                f"- our {name} / OSRL {name} samples/s, our whole step (sampling included) vs "
                f"OSRL's model step: "
                f"{ratio_text(whole, per_round(run.timing.rounds, osrl.rounds))}",
                f"- our {name} / OSRL {name} samples/s, model step only (our sampling seconds "
                f"taken out): "
                f"{ratio_text(model, per_round(run.timing.model_rounds, osrl.rounds))}"]
        names = " and ".join(self.labels[a] for a in self.algos)
        return [f"### {names} at batch {self.args.q_batch}", "", *self.method(), "",
                markdown(TIMING_HEADER, rows), "", *notes, ""]

    def targets(self) -> list[list[str]]:
        rows = []
        for algo in self.algos:
            name = self.labels[algo]
            whole, model = self.speedups(algo)
            measured = ("not measured" if whole is None
                        else f"{whole:.2f}x (our step minus sampling: {model:.2f}x)")
            rows.append([f"our {name} samples/s vs OSRL's (batch {self.args.q_batch}; ours with "
                         "sampling, OSRL's model step only)", measured,
                         f">= {MIN_SPEEDUP_VS_OSRL}x",
                         verdict(None if whole is None else whole >= MIN_SPEEDUP_VS_OSRL)])
        return rows

    def appendix(self) -> list[str]:
        return []


class FisorSection:
    """Item 6 of the module doc: our FISOR against the authors' JAX code at `--fisor-batch`."""

    osrl = False  # its peer is not OSRL's: the header's OSRL line leaves it out

    def __init__(self, args: argparse.Namespace, peer: Path | None, why: str) -> None:
        self.args, self.peer, self.why = args, peer, why
        self.ours = Ours("our FISOR", "fisor", list(FISOR_OVERRIDES), args.fisor_batch)
        self.fisor = {name: Timing(args.fisor_batch) for name in FISOR_VARIANTS}
        self.reports: dict[str, dict] = {}  # "time" -> the peer's last report

    @property
    def first(self) -> Ours:
        return self.ours

    def build(self, folder: Path) -> None:
        self.ours.build(folder)

    def run_round(self) -> None:
        """Ours, then the authors' (both variants in one process)."""
        data = self.ours.trainer.data
        self.ours.run(self.args.steps, self.args.warmup)
        if self.peer is None or self.errors():
            return
        report = measure_peer(self.fisor[FISOR_VARIANTS[0]], lambda: run_peer_fisor(
            self.peer, self.fisor, self.args, data.state_dim, data.act_dim),
            *list(self.fisor.values())[1:])
        if report is not None:
            self.reports["time"] = report

    def finish(self) -> None:
        drop_failed(*self.fisor.values())

    def errors(self) -> list[str]:
        return [t.error for t in self.fisor.values() if t.error][:1]

    def speedup(self, variant: str, timing: Timing | None = None) -> float | None:
        """Our samples/s (whole step, or `timing`'s) over the variant's."""
        peer = self.fisor[variant]
        ours = timing or self.ours.timing
        return ours.samples_per_s / peer.samples_per_s if peer.ok else None

    def peer_line(self) -> str:
        report = self.reports.get("time")
        if report is None:
            return f"not measured: {self.why or (self.errors() or ['no report'])[0]}"
        return (f"`{PEER_FISOR_VENV.relative_to(ROOT)}`: jax {report['jax']}, jaxlib "
                f"{report['jaxlib']}, flax {report['flax']}, optax {report['optax']}, numpy "
                f"{report['numpy']}; FISOR at {fisor_commit()} (`{FISOR_WORK.relative_to(ROOT)}`"
                f", cloned from {fisor_source()}); device {report['device']}, "
                f"threads {report['threads']}")

    def method(self) -> list[str]:
        args, report = self.args, self.reports.get("time", {})
        rows = "; ".join(f"`{name}`: actor {v['rows']['actor']} rows, value networks "
                         f"{v['rows']['critics']}, compile {v['compile_s']:.1f} s"
                         for name, v in report.get("variants", {}).items())
        params = f"ours {self.ours.parameters:,}" + (
            f", the authors' {report['parameters']:,}" if report else "")
        return [
            f"- FISOR peer: {self.peer_line()}",
            f"- method: {args.rounds} interleaved rounds (ours, then the authors' two variants in "
            f"one process) of {args.steps} timed steps each after {args.warmup} untimed warmup "
            f"steps, at batch {args.fisor_batch} on both sides; samples/s = batch x steps / "
            "seconds of the timed steps.",
            "- ours: whole `Trainer.train_step()` with `--set model.name=fisor` and "
            + ", ".join(f"`{o}`" for o in FISOR_OVERRIDES)
            + " (the authors' critics and values have none; their actor has 0.1), sampling "
            "one-step windows from the real data included. Theirs: `FISOR.create` with the "
            "`fisor` agent_kwargs of its configs/train_config.py (hidden 256, 3 residual blocks, "
            "T 5, N 16), the update on random batches on the device (loading and the JIT compile "
            f"excluded); {rows or 'no report'}. Parameters (targets included): {params}.",
        ]

    def lines(self) -> list[str]:
        """The section's markdown: method, the table and the ratios."""
        config = "hidden 256 x 2, actor 3 residual blocks, T 5, N 16, actor dropout 0.1"
        rows = [timing_row(self.ours.label, self.ours.describe, self.ours.timing)]
        rows += [timing_row(f"the authors' FISOR, `{name}`", config, timing, "excluded")
                 for name, timing in self.fisor.items()]
        notes = [f"- our FISOR / the authors' `{name}` samples/s, our whole step: "
                 f"{ratio_text(self.speedup(name), per_round(self.ours.timing.rounds, t.rounds))}"
                 f"; our step minus its sampling: {ratio_text(self.speedup_model(name))}"
                 for name, t in self.fisor.items()]
        return [f"### FISOR at batch {self.args.fisor_batch}", "", *self.method(), "",
                markdown(TIMING_HEADER, rows), "", *notes, ""]

    def speedup_model(self, variant: str) -> float | None:
        peer, ours = self.fisor[variant], self.ours.timing
        return ours.samples_per_s_without_sampling / peer.samples_per_s if peer.ok else None

    def targets(self) -> list[list[str]]:
        variant = FISOR_VARIANTS[0]
        whole, model = self.speedup(variant), self.speedup_model(variant)
        measured = ("not measured" if whole is None
                    else f"{whole:.2f}x (our step minus sampling: {model:.2f}x)")
        return [[f"our FISOR samples/s vs the authors' `{variant}` update (batch "
                 f"{self.args.fisor_batch}; ours with sampling, theirs on device-resident "
                 "random batches)", measured, f">= {MIN_SPEEDUP_VS_FISOR}x",
                 verdict(None if whole is None else whole >= MIN_SPEEDUP_VS_FISOR)]]

    def appendix(self) -> list[str]:
        return []


Section = CdtSection | QSection | FisorSection


# --- main -------------------------------------------------------------------------------------


def sections_arg(text: str) -> list[str]:
    """`--sections`: a comma-separated subset of SECTIONS, kept in SECTIONS' order."""
    asked = {part.strip() for part in text.split(",") if part.strip()}
    unknown = asked - set(SECTIONS)
    if unknown or not asked:
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of "
                                         f"{','.join(SECTIONS)}, got {text!r}")
    return [name for name in SECTIONS if name in asked]


def parse_args() -> argparse.Namespace:
    """The command line (module doc)."""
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
    parser.add_argument("--skip-peer", action="store_true", help="do not measure OSRL")
    parser.add_argument("--peer-workers", type=int, default=0,
                        help="DataLoader workers of OSRL's pipeline (OSRL's default is 8; 0 "
                        "loads in the training process, as ours does)")
    parser.add_argument("--sections", type=sections_arg, default=list(SECTIONS),
                        help=f"comma-separated comparisons to run, of {','.join(SECTIONS)} "
                        "(default: all)")
    parser.add_argument("--q-batch", type=int, default=PAPER_BATCH,
                        help="batch of the BCQ-L and CPQ comparisons, both sides")
    parser.add_argument("--fisor-batch", type=int, default=PAPER_BATCH,
                        help="batch of the FISOR comparison, both sides")
    return parser.parse_args()


def prepare_peer(args: argparse.Namespace, name: str = "OSRL",
                 ensure: Callable[[], tuple[Path | None, str]] = ensure_peer_venv
                 ) -> tuple[Path | None, str]:
    """(the peer venv's python, "") or (None, why it is not measured); `ensure` builds it."""
    if args.skip_peer:
        return None, "skipped (--skip-peer)"
    python, why = ensure()
    if python is None:
        print(f"{name} peer venv unavailable: {why}", file=sys.stderr)
        return None, f"not measured: {why}"
    return python, ""


def make_sections(args: argparse.Namespace, peer: Path | None) -> list[Section]:
    """The sections asked for; FISOR's prepares its own peer."""
    sections: list[Section] = []
    if "cdt" in args.sections:
        sections.append(CdtSection(args, peer))
    algos = [name for name in args.sections if name in Q_MODELS]
    if algos:
        sections.append(QSection(args, peer, algos))
    if "fisor" in args.sections:
        sections.append(FisorSection(args, *prepare_peer(args, "FISOR", ensure_fisor_peer)))
    return sections


def header(args: argparse.Namespace, sections: list[Section], loads: tuple[str, str],
           data_note: str, peer_why: str) -> list[str]:
    """The report's opening: machine, load, data and the peer."""
    import numpy as np
    import torch

    first = sections[0].first.trainer
    data, device = first.data, first.device
    osrl = [s for s in sections if s.osrl]
    reports = [r for s in osrl for r in s.reports.values()]
    errors = [e for s in osrl for e in s.errors()]
    note = peer_why or (peer_note(reports) if reports
                        else f"not measured: {errors[0] if errors else 'no report'}")
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return [
        "## Training throughput (`benchmarks/train_bench.py`)",
        "",
        f"- machine: nproc {cpus} ({os.cpu_count()} online), {cpu_model()}; Python "
        f"{platform.python_version()}, torch {torch.__version__}, numpy {np.__version__}; "
        f"torch threads {torch.get_num_threads()} (ours) and {args.threads} (peers); "
        f"device {device}",
        f"- load before: `{loads[0]}`",
        f"- load after: `{loads[1]}`",
        f"- data: {', '.join(TASKS)}, {EPISODES} random-policy episodes each "
        f"({sum(t.train.n_steps for t in data.tasks)} train steps; state dim padded to "
        f"{data.state_dim}, act dim {data.act_dim}); {data_note} under "
        f"`{WORK.relative_to(ROOT)}/`",
        *([f"- OSRL peer: {note}"] if osrl else []),
        f"- sections: {', '.join(args.sections)}",
        "",
    ]


def main() -> None:
    """Measure the chosen sections, interleaved round by round; print the markdown report."""
    args = parse_args()
    load_before = load()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    data_note = ensure_data()
    import torch

    torch.set_num_threads(args.threads)
    wants_osrl = any(name != "fisor" for name in args.sections)
    peer, peer_why = prepare_peer(args) if wants_osrl else (None, "")
    sections = make_sections(args, peer)
    for section in sections:
        section.build(WORK / "runs")
    for r in range(args.rounds):
        print(f"round {r + 1}/{args.rounds} ...", file=sys.stderr, flush=True)
        for section in sections:
            section.run_round()
    for section in sections:
        section.finish()
    lines = header(args, sections, (load_before, load()), data_note, peer_why)
    for section in sections:
        lines += section.lines()
    lines += ["### Targets", "", markdown(["target", "measured", "threshold", "result"],
                                          [row for s in sections for row in s.targets()])]
    for section in sections:
        lines += section.appendix()
    print("\n".join(lines))


if __name__ == "__main__":
    main()
