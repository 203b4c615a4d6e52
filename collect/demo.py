"""`make demo`: the main job on an embedded default, on the CPU, in well under a minute.

Until the trainer exists the demo records a few episodes from two real Bullet envs with a random
policy, writes them in DSRL layout, validates them, converts them through Parquet and MCAP and
back, checks the content hash survived, registers them in a manifest, splits them and prints the
Table 4 statistics. Everything goes under `runs/demo/`; a second run reuses what is there.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

DEMO_ENVS = ("SafetyBallRun-v0", "SafetyCarRun-v0")
DEMO_EPISODES = 5
DEMO_DIR = Path("runs/demo")


def _geodt(*args: str) -> None:
    print(f"\n$ geodt {' '.join(args)}", flush=True)
    subprocess.run([sys.executable, "-m", "cli", *args], check=True)


def record(env_id: str, path: Path) -> None:
    """Record the demo episodes of one env unless the file is already there."""
    from collect.random_policy import record_random_episodes
    from dataset import io

    if path.exists():
        print(f"reusing {path}")
        return
    data = record_random_episodes(env_id, DEMO_EPISODES, seed=0)
    io.write(path, data)
    print(f"recorded {data.n_episodes} episodes ({data.n_transitions} steps) of {env_id} "
          f"-> {path}")


def main() -> None:
    data_dir = DEMO_DIR / "data"
    os.environ["GEODT_DATA"] = str(data_dir)
    manifest = DEMO_DIR / "demo.yaml"
    files = [data_dir / f"{env_id}-random-{DEMO_EPISODES}.hdf5" for env_id in DEMO_ENVS]
    for env_id, path in zip(DEMO_ENVS, files, strict=True):
        record(env_id, path)
    _geodt("dataset", "validate", *map(str, files))
    for path in files:
        parquet, mcap = path.with_suffix(".parquet"), path.with_suffix(".mcap")
        back = path.with_name(path.stem + "-roundtrip.hdf5")
        _geodt("dataset", "convert", str(path), str(parquet))
        _geodt("dataset", "convert", str(parquet), str(mcap))
        _geodt("dataset", "convert", str(mcap), str(back))
        _geodt("dataset", "info", str(back))
        _geodt("dataset", "register", str(path), "--manifest", str(manifest))
    _geodt("dataset", "split", "--manifest", str(manifest))
    _geodt("dataset", "stats", "--manifest", str(manifest))
    print(f"\ndemo outputs are under {DEMO_DIR}/")


if __name__ == "__main__":
    main()
