"""Creating Bullet-Safety-Gym environments reproducibly.

Three pitfalls of the env package are handled here:

- The envs ignore `reset(seed=...)`: every random draw comes from the global `random` and
  `np.random` modules, some of them in the constructor. A per-env generator seeds both modules
  before `gym.make` and again before every reset.
- Reach tasks move an obstacle by reading the wall clock (`time.time()`), so the data would depend
  on how fast the machine runs. The env module's clock is replaced by a simulated one that each
  env sets to its own elapsed simulated time (steps x dt) before it steps.
- The builder silences C-level output by looking up `sys.stdout`/`sys.stderr` by name, which fails
  when they are replaced (pytest capture, notebooks): it is given the real streams meanwhile.
"""

from __future__ import annotations

import random
import sys
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np

from geodt.core.errors import OptionError

SEED_BOUND = 2**31 - 1


@contextmanager
def real_std_streams() -> Iterator[None]:
    """Give the env package the process's real stdout and stderr for a moment."""
    replaced = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__
    try:
        yield
    finally:
        sys.stdout, sys.stderr = replaced


class SimulatedClock:
    """Stands in for the `time` module inside the env package: `time()` is simulated seconds."""

    def __init__(self) -> None:
        self.now = 0.0

    def time(self) -> float:
        return self.now


CLOCK = SimulatedClock()


def import_bullet_envs() -> None:
    """Register the Bullet-Safety-Gym envs and install the simulated clock (call this inside
    every worker process too: workers start with forkserver and import nothing by themselves)."""
    with real_std_streams(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import bullet_safety_gym  # noqa: F401
        import bullet_safety_gym.envs.bases as bases
        import bullet_safety_gym.envs.builder  # noqa: F401
    bases.time = CLOCK


def flat_size(space: gym.Space) -> int:
    """How many numbers one element of `space` holds (the product of its shape)."""
    if space.shape is None:
        raise OptionError(None, "space", f"a {type(space).__name__} has no shape; expected a "
                                         f"space of arrays")
    return int(np.prod(space.shape))


def seed_global_modules(rng: np.random.Generator) -> int:
    """Seed `random` and `np.random` from `rng`; returns the seed used."""
    seed = int(rng.integers(SEED_BOUND))
    random.seed(seed)
    np.random.seed(seed)
    return seed


class ReproducibleEnv(gym.Wrapper):
    """A Bullet env whose construction, resets and moving obstacles depend only on `seed`.

    Every step's info carries `episode_seed`, the seed its episode's reset used. The same seed
    gives the same sequence of episodes; a single episode does not replay exactly from its
    `episode_seed` in another env, because some physics state survives a reset (the first
    observation after a reset differs by ~1e-2 between a fresh env and a reused one).
    """

    def __init__(self, env_id: str, seed: int) -> None:
        import_bullet_envs()
        self.rng = np.random.default_rng(seed)
        seed_global_modules(self.rng)
        with real_std_streams(), warnings.catch_warnings():
            # Every Box construction warns about an overflow in a cast; harmless.
            warnings.simplefilter("ignore", RuntimeWarning)
            env = gym.make(env_id)
        super().__init__(env)
        self.env_id = env_id
        self.dt = float(env.unwrapped.dt)  # type: ignore[attr-defined]
        self.sim_time = 0.0
        self.episode_seed = -1

    @property
    def max_episode_steps(self) -> int:
        """The env's time limit in steps."""
        spec = self.env.spec
        steps = None if spec is None else spec.max_episode_steps
        if steps is None:
            raise OptionError(None, self.env_id, "registered without a time limit "
                                                 "(max_episode_steps); expected one")
        return int(steps)

    @property
    def action_box(self) -> gym.spaces.Box:
        """The action space, a Box whose bounds the policies' actions are drawn within."""
        space = self.action_space
        if not isinstance(space, gym.spaces.Box):
            raise OptionError(None, self.env_id, f"its actions are a {type(space).__name__}; "
                                                 f"expected a Box")
        return space

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        self.episode_seed = seed_global_modules(self.rng)
        self.sim_time = 0.0
        CLOCK.now = 0.0
        with real_std_streams():
            obs, info = self.env.reset(**kwargs)
        return obs, {**info, "episode_seed": self.episode_seed}

    def step(self, action: np.ndarray) -> tuple:
        CLOCK.now = self.sim_time
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.sim_time += self.dt
        info["episode_seed"] = self.episode_seed
        return obs, reward, terminated, truncated, info

    def reseed(self, seed: int) -> None:
        """Restart the env's generator: the following resets draw from `seed` alone."""
        self.rng = np.random.default_rng(seed)

    def rng_state(self) -> Mapping[str, Any]:
        return self.rng.bit_generator.state

    def set_rng_state(self, state: Mapping[str, Any]) -> None:
        self.rng.bit_generator.state = state

