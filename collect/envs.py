"""Creating Bullet-Safety-Gym environments reproducibly.

The envs ignore `reset(seed=...)`: every random draw comes from the global `random` and
`np.random` modules, some of them in the constructor. So a per-env generator seeds both modules
before `gym.make` and again before every reset.
"""

from __future__ import annotations

import random
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

import gymnasium as gym
import numpy as np

SEED_BOUND = 2**31 - 1


@contextmanager
def real_std_streams() -> Iterator[None]:
    """Give the env package the process's real stdout and stderr for a moment.

    Its builder silences C-level output by looking up `sys.stdout`/`sys.stderr` by name, which
    fails when they are replaced (pytest capture, notebooks, rich consoles).
    """
    replaced = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__
    try:
        yield
    finally:
        sys.stdout, sys.stderr = replaced


def import_bullet_envs() -> None:
    """Register the Bullet-Safety-Gym envs (import inside worker processes too)."""
    with real_std_streams(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import bullet_safety_gym  # noqa: F401
        import bullet_safety_gym.envs.builder  # noqa: F401


def seed_global_modules(rng: np.random.Generator) -> int:
    """Seed `random` and `np.random` from `rng`; returns the seed used."""
    seed = int(rng.integers(SEED_BOUND))
    random.seed(seed)
    np.random.seed(seed)
    return seed


class SeededEnv:
    """A Bullet env whose construction and every reset are seeded from one generator."""

    def __init__(self, env_id: str, seed: int) -> None:
        import_bullet_envs()
        self.env_id = env_id
        self.rng = np.random.default_rng(seed)
        seed_global_modules(self.rng)
        with real_std_streams(), warnings.catch_warnings():
            # Every Box construction warns about an overflow in a cast; harmless.
            warnings.simplefilter("ignore", RuntimeWarning)
            self.env = gym.make(env_id)
        self.last_reset_seed = -1

    @property
    def max_episode_steps(self) -> int:
        return int(self.env.spec.max_episode_steps)

    def reset(self) -> np.ndarray:
        self.last_reset_seed = seed_global_modules(self.rng)
        obs, _ = self.env.reset()
        return obs

    def close(self) -> None:
        self.env.close()
