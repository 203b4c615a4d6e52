"""Time DSRL's own loader on one HDF5 file; run inside the peer venv (`benchmarks/.peer-venv`).

Usage: `python peer_dsrl_load.py FILE OBS_DIM ACT_DIM`. Prints one JSON line: the seconds spent
in `OfflineEnv.get_dataset(FILE)` plus finding trajectories the way DSRL does
(`np.where((terminals == 1) | (timeouts == 1))`), and the process's peak RSS. Nothing from geodt
is imported here: the peer venv holds only dsrl 0.1.0 (no deps), gymnasium, h5py, numpy, tqdm.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time

os.environ.setdefault("DSRL_SUPPRESS_IMPORT_ERROR", "1")
IMPORT_START = time.perf_counter()

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from dsrl.offline_env import OfflineEnv  # noqa: E402
from peer_venv import rss_kib  # noqa: E402  (stdlib only; this script's folder is on sys.path)


class BenchOfflineEnv(OfflineEnv):
    """An OfflineEnv with only the spaces `get_dataset` checks the file against.

    DSRL's own envs get their spaces from the wrapped simulator; `OfflineEnv.__init__` itself
    sets nothing else that `get_dataset` reads, so the spaces are all this needs.
    """

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)


def main(argv: list[str]) -> None:
    """Load the file through DSRL and print timing and memory as JSON."""
    path, obs_dim, act_dim = argv[0], int(argv[1]), int(argv[2])
    env = BenchOfflineEnv(obs_dim, act_dim)
    import_seconds = time.perf_counter() - IMPORT_START
    before = rss_kib()
    start = time.perf_counter()
    data = env.get_dataset(path)
    done_idx = np.where((data["terminals"] == 1) | (data["timeouts"] == 1))[0]
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"seconds": seconds, "maxrss_kib": peak, "rss_before_kib": before,
                      "import_seconds": import_seconds,
                      "extra": {"episodes": int(len(done_idx)),
                                "transitions": int(len(data["terminals"]))}}))


if __name__ == "__main__":
    main(sys.argv[1:])
