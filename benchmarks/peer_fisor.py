"""The authors' FISOR (ZhengYinan-AIR/FISOR, JAX/Flax) for the benchmarks; run in its peer venv.

    python peer_fisor.py time --fisor DIR --obs-dim 8 --act-dim 2 --batch 512 --steps 10
        [--warmup 2] [--variants update,full] [--threads 2] [--seed 0]
    python peer_fisor.py train --fisor DIR --spec SPEC.json --reward-range R_MIN R_MAX
        --episode-len 200 --steps 2000 --batch 256 --seed 0 --out params.pickle [--threads 1]
    python peer_fisor.py serve --fisor DIR --params params.pickle [--seed 0] [--threads 1]

DIR is a clone of the FISOR repository; its `jaxrl5` package and `configs/train_config.py` are
imported from there at run time (nothing of FISOR is copied here, nothing of geodt imported).
The learner is `jaxrl5.agents.FISOR.create` with the `fisor` structure of its training config
(the `agent_kwargs`: hidden 256, 3 residual blocks, T = 5, N = 16, ...), for `--obs-dim` /
`--act-dim` spaces; `env_max_steps` only sets a threshold that its `hj` critic never reads.
FISOR's `dsrl_datasets` imports the DSRL package to register its environments; where it is not
installed an empty module stands in for it (the data come from the spec, not from DSRL).

- `time`: the learner's update timed on random batches of FISOR's dataset columns, made and put
  on the device before timing; the first call (the JIT compile) and `--warmup` calls are not
  timed. Variants: `update` is FISOR's own `agent.update` (its actor twice, on the two halves of
  the batch, the four value networks on the batch's first 256 rows); `full` composes its own
  `update_actor`, `update_v`, `update_q`, `update_vc` and `update_qc` in that order, each once on
  the whole batch (the work of one step of geodt's FISOR), jitted as one function. One JSON line:
  each variant's step seconds, compile seconds, rows per part, parameters.
- `train`: the spec's train-split rows (as `train_bench.write_peer_spec` writes them) become a
  DSRL-style dataset dict passed through FISOR's own `DSRLDataset` (done = terminal or timeout,
  cost -> h = +cost_scale where the step costs, -1 where not, actions clipped to 1 - 1e-5) and its
  `normalize_returns` (rewards / (r_max - r_min) x the episode length); `--steps` calls of
  `agent.update(ds.sample_jax(batch))` as its training script makes them. The agent is saved with
  its own `save` (a pickled flax state dict) to a temporary folder, then renamed to `--out`;
  `--out`.json, written first, records the dims the agent was built with. One JSON line.
- `serve`: the saved agent (`FISOR.load`), its random key reseeded with `--seed`, answers frames
  on stdin/stdout (`peer_frames`: a batch of raw observations in, a batch of actions out), each
  row through FISOR's own `eval_actions` (16 candidates from the averaged actor's DDPM chain, the
  one of least Qh), which draws fresh noise at every call. Anything the code prints goes to
  stderr; the process ends with its stdin.

`--threads N`: for N = 1 XLA's multi-threaded Eigen is turned off (one intra-op thread, the
process not pinned); a larger N below the CPUs the process may use keeps it on N of them (XLA
sizes its thread pool from them).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import tempfile
import time
import types
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
from peer_frames import read_array, write_array
from peer_osrl_parity import COLUMNS, read_transitions
from peer_timing import time_steps

PARTS = ("score_model", "target_score_model", "critic", "target_critic", "value",
         "safe_critic", "safe_target_critic", "safe_value")
CRITIC_ROWS = 256  # the rows of a batch that FISOR's `update` gives its value networks


def parse_args(argv: list[str]) -> argparse.Namespace:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=("time", "train", "serve"))
    parser.add_argument("--fisor", required=True, type=Path, help="a clone of FISOR's repository")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--obs-dim", type=int, default=8)
    parser.add_argument("--act-dim", type=int, default=2)
    parser.add_argument("--batch", type=int, help="default: the training config's batch_size")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--variants", default="update,full")
    parser.add_argument("--spec", help="train: the HDF5 file and train-split episodes")
    parser.add_argument("--reward-range", type=float, nargs=2, metavar=("R_MIN", "R_MAX"))
    parser.add_argument("--episode-len", type=int, default=1000, help="the task's time limit")
    parser.add_argument("--out", help="train: where the agent's params go")
    parser.add_argument("--params", help="serve: the agent saved by `train`")
    return parser.parse_args(argv)


def limit_threads(threads: int) -> None:
    """XLA on `threads` threads (before jax is imported): one is XLA's single-threaded Eigen;
    fewer than the CPUs this process may use keeps it on that many of them."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    if threads <= 1:
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = (f"{flags} --xla_cpu_multi_thread_eigen=false "
                                   "intra_op_parallelism_threads=1").strip()
        return
    cpus = sorted(os.sched_getaffinity(0))
    if threads < len(cpus):
        os.sched_setaffinity(0, cpus[:threads])


def fisor_config(source: Path) -> Any:
    """The `fisor` structure of FISOR's training config (its ConfigDict)."""
    path = source / "configs" / "train_config.py"
    spec = importlib.util.spec_from_file_location("fisor_train_config", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"{path}: not a Python module")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config("fisor")


def import_fisor(source: Path) -> Any:
    """FISOR's `jaxrl5` package from the clone, with DSRL stubbed where it is missing."""
    sys.path.insert(0, str(source))
    if importlib.util.find_spec("dsrl") is None:
        sys.modules["dsrl"] = types.ModuleType("dsrl")
    import jaxrl5

    return jaxrl5


def create_agent(source: Path, obs_dim: int, act_dim: int, seed: int,
                 episode_len: int) -> tuple[Any, Any]:
    """FISOR's learner at its training config's settings, and that config."""
    import gymnasium as gym

    import_fisor(source)
    from jaxrl5.agents import FISOR

    config = fisor_config(source)
    kwargs = dict(config.agent_kwargs)
    kwargs.pop("model_cls")
    kwargs["env_max_steps"] = episode_len
    observations = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    actions = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)
    return FISOR.create(seed, observations, actions, **kwargs), config


def parameter_count(agent: Any) -> int:
    """Parameters of every network the agent holds, targets included."""
    import jax

    return sum(int(leaf.size) for part in PARTS
               for leaf in jax.tree_util.tree_leaves(getattr(agent, part).params))


def versions() -> dict[str, str]:
    return {name: version(name) for name in ("jax", "jaxlib", "flax", "optax", "numpy")}


# --- time -------------------------------------------------------------------------------------


def full_batch_update(agent: Any, batch: Any) -> tuple[Any, dict]:
    """Each part of FISOR's learner once on the whole batch, in the order its `update` takes
    them (module docstring: the `full` variant)."""
    agent, actor = agent.update_actor(batch)
    agent, value = agent.update_v(batch)
    agent, critic = agent.update_q(batch)
    agent, safe_value = agent.update_vc(batch)
    agent, safe_critic = agent.update_qc(batch)
    return agent, {**actor, **value, **critic, **safe_value, **safe_critic}


def random_batches(n: int, args: argparse.Namespace, batch: int) -> list[dict]:
    """`n` batches of FISOR's dataset columns (h in {+25, -1}), on the device."""
    import jax

    rng = np.random.default_rng(args.seed)
    d, A = args.obs_dim, args.act_dim
    out = []
    for _ in range(n):
        columns = {"observations": rng.standard_normal((batch, d)),
                   "next_observations": rng.standard_normal((batch, d)),
                   "actions": rng.uniform(-1, 1, (batch, A)), "rewards": rng.random(batch),
                   "costs": np.where(rng.random(batch) < 0.1, 25.0, -1.0),
                   "masks": (rng.random(batch) >= 0.01).astype(float)}
        out.append(jax.device_put({k: v.astype(np.float32) for k, v in columns.items()}))
    return out


def time_variant(update: Any, agent: Any, batches: list[dict],
                 args: argparse.Namespace) -> dict[str, Any]:
    """The compile, then `args.warmup` untimed and `args.steps` timed calls of `update`."""
    import jax

    state = {"agent": agent, "calls": 0}

    def step() -> None:
        batch = batches[state["calls"] % len(batches)]
        state["agent"], info = update(state["agent"], batch)
        jax.block_until_ready((state["agent"], info))
        state["calls"] += 1

    start = time.perf_counter()
    step()
    compile_s = time.perf_counter() - start
    times, _ = time_steps(None, step, args.warmup, args.steps, False)
    return {"times": times, "compile_s": compile_s}


def time_mode(args: argparse.Namespace) -> dict[str, Any]:
    """Each asked variant timed on its own fresh agent (module docstring)."""
    import jax

    agent, config = create_agent(args.fisor, args.obs_dim, args.act_dim, args.seed,
                                 args.episode_len)
    batch = args.batch or config.batch_size
    batches = random_batches(args.warmup + args.steps + 1, args, batch)
    updates = {"update": lambda a, b: a.update(b), "full": jax.jit(full_batch_update)}
    rows = {"update": {"actor": f"2 x {batch // 2}", "critics": min(batch, CRITIC_ROWS)},
            "full": {"actor": str(batch), "critics": batch}}
    report: dict[str, Any] = {"batch": batch, "variants": {}}
    for name in args.variants.split(","):
        timed = time_variant(updates[name], agent, batches, args)
        report["variants"][name] = {**timed, "rows": rows[name]}
    report.update(parameters=parameter_count(agent), threads=args.threads,
                  device=str(jax.devices()[0].platform), **versions())
    return report


# --- train ------------------------------------------------------------------------------------


class SpecEnv:
    """What FISOR's `DSRLDataset` and training script read of a DSRL environment, served from the
    spec's rows: `get_dataset()`, the reward range, the time limit, the episode costs (printed)."""

    def __init__(self, data: dict[str, np.ndarray], reward_range: list[float],
                 episode_len: int) -> None:
        self.data = data
        self.min_episode_reward, self.max_episode_reward = reward_range
        self._max_episode_steps = episode_len
        ends = np.flatnonzero(data["terminals"] | data["timeouts"])
        costs = np.add.reduceat(data["costs"], np.concatenate([[0], ends[:-1] + 1]))
        self.max_episode_cost, self.min_episode_cost = float(costs.max()), float(costs.min())

    def get_dataset(self) -> dict[str, np.ndarray]:
        return dict(self.data)


def train_mode(args: argparse.Namespace) -> dict[str, Any]:
    """Read, build FISOR's dataset and learner, update `args.steps` times, save."""
    data, _ = read_transitions(args.spec, (*COLUMNS, "timeouts"))
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    agent, config = create_agent(args.fisor, obs_dim, act_dim, args.seed, args.episode_len)
    from jaxrl5.data.dsrl_datasets import DSRLDataset

    env = SpecEnv(data, args.reward_range, args.episode_len)
    dataset = DSRLDataset(env, critic_type=config.agent_kwargs.critic_type,
                          cost_scale=config.dataset_kwargs.cost_scale)
    dataset.normalize_returns(env.max_episode_reward, env.min_episode_reward,
                              env._max_episode_steps)
    dataset.seed(args.seed)
    batch = args.batch or config.batch_size
    start = time.perf_counter()
    info: dict = {}
    for _ in range(args.steps):
        agent, info = agent.update(dataset.sample_jax(batch))
    seconds = time.perf_counter() - start
    meta = {"obs_dim": obs_dim, "act_dim": act_dim, "episode_len": args.episode_len,
            "steps": args.steps, "batch": batch, "seed": args.seed, "seconds": seconds,
            "transitions": len(dataset), **versions(),
            "last": {k: float(v) for k, v in info.items()}}
    save_agent(agent, Path(args.out), meta)
    return meta


def save_agent(agent: Any, out: Path, meta: dict[str, Any]) -> None:
    """`out`.json, then the agent through its own `save` into a temporary folder beside `out`,
    renamed to `out`."""
    out.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{out}.json").write_text(json.dumps(meta, indent=1))
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=f".{out.name}.") as folder:
        agent.save(folder, 1)
        os.replace(Path(folder) / "model1.pickle", out)


# --- serve ------------------------------------------------------------------------------------


def serve_mode(args: argparse.Namespace) -> None:
    """Answer observation frames with FISOR's `eval_actions`, row by row, until stdin ends."""
    import jax

    channel_in, channel_out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # frames only on the real stdout
    meta = json.loads(Path(f"{args.params}.json").read_text())
    agent, _ = create_agent(args.fisor, meta["obs_dim"], meta["act_dim"], 0, meta["episode_len"])
    agent = agent.load(args.params).replace(rng=jax.random.PRNGKey(args.seed))
    while (observations := read_array(channel_in)) is not None:
        actions = []
        for row in observations:
            action, agent = agent.eval_actions(row)
            actions.append(np.asarray(action, np.float32).reshape(-1))
        write_array(channel_out, np.stack(actions) if actions
                    else np.zeros((0, meta["act_dim"]), np.float32))


def main(argv: list[str]) -> None:
    """Run the mode; `time` and `train` print their JSON report as the last stdout line."""
    args = parse_args(argv)
    limit_threads(args.threads)
    if args.mode == "serve":
        serve_mode(args)
        return
    if args.mode == "train" and not (args.spec and args.out and args.reward_range):
        raise SystemExit("train needs --spec, --out and --reward-range")
    report = time_mode(args) if args.mode == "time" else train_mode(args)
    print(json.dumps(report))


if __name__ == "__main__":
    main(sys.argv[1:])
