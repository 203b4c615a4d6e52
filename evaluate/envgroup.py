"""The environments of one task stepped together, in this process and optionally in workers.

`EnvGroup(env_id, n, workers)` holds `n` `ReproducibleEnv`s. With `workers=0` they all live in
this process and `step` runs them one after another. With `workers=W > 0` they are split into
W + 1 contiguous blocks of (nearly) equal size: this process keeps the first and steps it
itself, each of W worker processes (started with forkserver, as the collector's are, one
BLAS/OpenMP thread each) builds and owns one of the others. `step` sends every worker its envs'
actions, steps its own block meanwhile, and returns all results in row order. The model forward
of a rollout stays in the calling process, so one batched forward still serves all n envs.

The envs are the same objects in the same states either way (each env's generator, physics and
simulated clock are its own), so a rollout gives the same episodes with or without workers.

When workers pay: Bullet holds the GIL while it steps, so threads cannot step envs side by side;
processes can, at the price of a message per worker and step and of the workers' start (they
import the envs first; the figures are in docs/benchmarks.md). Measured on a 2-core machine they
do not pay; they are meant for machines with more cores, where the serial env steps are what is
left of an evaluation step once the forward is batched.

An error in `step` or `reset` (a worker's, or Ctrl-C while replies are pending) closes the group:
the workers' pipes may hold unread replies, so it cannot be used on. The one-thread cap reaches
the workers through the forkserver's environment, so it holds when this module starts the
forkserver (as `geodt eval` does); a forkserver started earlier keeps its own settings.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np

from geodt.collect.envs import ReproducibleEnv
from geodt.collect.workers import environment, worker_threads
from geodt.core.errors import OptionError

__all__ = ["EnvGroup", "StepResult", "action_bounds", "worker_count"]

T = TypeVar("T")


@dataclass(frozen=True)
class StepResult:
    """What one `EnvGroup.step` returned for its rows, in row order."""

    observations: np.ndarray  # (rows, obs_dim) float32
    rewards: np.ndarray  # (rows,) float64
    costs: np.ndarray  # (rows,) float64: info["cost"], 0 when absent
    done: np.ndarray  # (rows,) bool: terminated or truncated


def _step_envs(envs: list[ReproducibleEnv], rows: np.ndarray, actions: np.ndarray) -> StepResult:
    """Step `envs[rows[i]]` with `actions[i]`, one after another."""
    observations, rewards, costs, done = [], [], [], []
    for row, action in zip(rows, actions, strict=True):
        obs, reward, terminated, truncated, info = envs[row].step(action)
        observations.append(obs)
        rewards.append(float(reward))
        costs.append(float(info.get("cost", 0.0)))
        done.append(bool(terminated or truncated))
    return StepResult(np.asarray(observations, np.float32).reshape(len(rows), -1),
                      np.asarray(rewards, np.float64), np.asarray(costs, np.float64),
                      np.asarray(done, bool))


def _reset_env(env: ReproducibleEnv, seed: int) -> np.ndarray:
    env.reseed(seed)
    obs, _ = env.reset()
    return np.asarray(obs, np.float32)


def _serve(connection: Connection, env_id: str, count: int) -> None:
    """A worker's loop: build `count` envs, then answer step, reset and close requests.

    Ctrl-C is left to the calling process, which closes the workers; a worker whose caller is
    gone sees its pipe end and exits."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    envs: list[ReproducibleEnv] = []
    try:
        envs = [ReproducibleEnv(env_id, seed=0) for _ in range(count)]
        connection.send(("ok", None))  # built
        while True:
            command, args = connection.recv()
            if command == "close":
                break
            if command == "step":
                connection.send(("ok", _step_envs(envs, *args)))
            else:
                slot, seed = args
                connection.send(("ok", _reset_env(envs[slot], seed)))
    except Exception:  # the caller re-raises it with this traceback
        with contextlib.suppress(OSError):
            connection.send(("error", traceback.format_exc()))
    finally:
        for env in envs:
            env.close()
        connection.close()


def action_bounds(env_id: str, space: gym.Space) -> tuple[np.ndarray, np.ndarray]:
    """The lowest and highest action of `env_id`'s Box action space; another kind of space is
    refused (rollouts clip continuous actions into these bounds)."""
    if not isinstance(space, gym.spaces.Box):
        raise OptionError(None, "env_id", f"{env_id}: its action space is a "
                          f"{type(space).__name__}; evaluation needs a Box (continuous actions)")
    return space.low, space.high


def worker_count(n: int, workers: int) -> int:
    """How many worker processes `EnvGroup(env_id, n, workers)` starts: every block, this
    process's included, gets at least one env."""
    return max(0, min(workers, n - 1))


class EnvGroup:
    """`n` envs of `env_id` stepped together (see the module docstring); a context manager."""

    def __init__(self, env_id: str, n: int, workers: int = 0) -> None:
        if n < 1 or workers < 0:
            raise ValueError(f"an EnvGroup needs n >= 1 and workers >= 0, got {n}, {workers}")
        self.env_id, self.n = env_id, n
        bounds = np.linspace(0, n, worker_count(n, workers) + 2).round().astype(int)
        blocks = [range(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        self.local = len(blocks[0])  # rows [0, local) are stepped in this process
        self.blocks: list[range] = []  # the workers' rows
        self.connections: list[Connection] = []
        self.processes: list[BaseProcess] = []
        self.envs: list[ReproducibleEnv] = []
        try:
            self._start_workers(blocks[1:])
            # built while the workers build theirs
            self.envs = [ReproducibleEnv(env_id, seed=0) for _ in range(self.local)]
            for connection in self.connections:
                self._receive(connection)  # the worker's envs are built
            self.action_low, self.action_high = action_bounds(env_id, self.envs[0].action_space)
        except BaseException:
            self.close()
            raise

    @property
    def workers(self) -> int:
        """Number of worker processes."""
        return len(self.processes)

    def _start_workers(self, blocks: list[range]) -> None:
        context = multiprocessing.get_context("forkserver")
        with environment(worker_threads(1)):
            for block in blocks:
                parent, child = context.Pipe()
                process = context.Process(target=_serve, args=(child, self.env_id, len(block)),
                                          daemon=True)
                process.start()
                child.close()
                self.blocks.append(block)
                self.connections.append(parent)
                self.processes.append(process)

    def _talk(self, action: Callable[[Connection], T], connection: Connection) -> T:
        """`action(connection)` (a send or a receive), a vanished worker said as such."""
        try:
            return action(connection)
        except (EOFError, OSError) as error:  # the pipe broke or closed: the worker is gone
            raise RuntimeError(f"an env worker of {self.env_id} exited unexpectedly") from error

    def _send(self, connection: Connection, message: tuple) -> None:
        self._talk(lambda c: c.send(message), connection)

    def _receive(self, connection: Connection) -> Any:
        status, answer = self._talk(Connection.recv, connection)
        if status == "error":
            raise RuntimeError(f"an env worker of {self.env_id} failed:\n{answer}")
        return answer

    def _closing_on_error(self, call: Callable[[], T]) -> T:
        """`call()`; on any error the group is closed first (see the module docstring)."""
        if self.closed:
            raise RuntimeError(f"this EnvGroup of {self.env_id} is closed")
        try:
            return call()
        except BaseException:
            self.close()
            raise

    @property
    def closed(self) -> bool:
        return not self.envs

    def reset(self, slot: int, seed: int) -> np.ndarray:
        """Reseed env `slot` with `seed` and reset it; its first observation (float32)."""
        if not 0 <= slot < self.n:
            raise ValueError(f"slot {slot} is out of range for {self.n} envs")
        return self._closing_on_error(lambda: self._reset(slot, seed))

    def _reset(self, slot: int, seed: int) -> np.ndarray:
        if slot < self.local:
            return _reset_env(self.envs[slot], seed)
        worker = next(w for w, block in enumerate(self.blocks) if slot in block)
        self._send(self.connections[worker], ("reset", (slot - self.blocks[worker].start, seed)))
        return self._receive(self.connections[worker])

    def step(self, rows: np.ndarray, actions: np.ndarray) -> StepResult:
        """Step env `rows[i]` with `actions[i]`; the results in the order of `rows` (distinct
        row indices in [0, n), at least one)."""
        rows = np.asarray(rows)
        if (rows.ndim != 1 or not len(rows) or len(actions) != len(rows)
                or rows.min() < 0 or rows.max() >= self.n or len(np.unique(rows)) < len(rows)):
            raise ValueError(f"step needs distinct rows in [0, {self.n}) and one action per "
                             f"row, got rows {rows.tolist()} and {len(actions)} actions")
        return self._closing_on_error(lambda: self._step(rows, actions))

    def _step(self, rows: np.ndarray, actions: np.ndarray) -> StepResult:
        asked = []
        for connection, block in zip(self.connections, self.blocks, strict=True):
            mine = (rows >= block.start) & (rows < block.stop)
            if mine.any():
                self._send(connection, ("step", (rows[mine] - block.start, actions[mine])))
                asked.append((connection, mine))
        here = rows < self.local
        parts = [(here, _step_envs(self.envs, rows[here], actions[here]))] if here.any() else []
        parts += [(mine, self._receive(connection)) for connection, mine in asked]
        return parts[0][1] if len(parts) == 1 else _merge(parts, len(rows))

    def close(self) -> None:
        """Close every env and stop the workers."""
        for env in self.envs:
            env.close()
        self.envs = []
        for connection in self.connections:
            with contextlib.suppress(OSError):  # a worker that already died
                connection.send(("close", ()))
            connection.close()
        for process in self.processes:
            process.join(timeout=10)
            if process.is_alive():
                process.kill()
                process.join()
        self.connections, self.processes, self.blocks = [], [], []

    def __enter__(self) -> EnvGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _merge(parts: list[tuple[np.ndarray, StepResult]], n: int) -> StepResult:
    """The blocks' results put back in row order (`parts`: each block's row mask and result)."""
    width = parts[0][1].observations.shape[1]
    merged = StepResult(np.empty((n, width), np.float32), np.empty(n), np.empty(n),
                        np.empty(n, bool))
    for mine, part in parts:
        for name in ("observations", "rewards", "costs", "done"):
            getattr(merged, name)[mine] = getattr(part, name)
    return merged
