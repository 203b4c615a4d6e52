"""Peer environments for the benchmarks: a separate venv per peer project, built on first use.

Peers (DSRL, OSRL) are never dependencies of geodt; each benchmark installs its peer into a venv of
its own under `benchmarks/` (git-ignored) and runs it there in a subprocess.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

BUILD_TIMEOUT_S = 900


def rss_kib() -> int:
    """Current resident set size in KiB (Linux /proc)."""
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def venv_python(folder: Path) -> Path:
    return folder / "bin" / "python"


def build(folder: Path, install_steps: list[list[str]]) -> None:
    """Create the venv and run the install steps (argv lists); removed again on failure, so that
    the next run tries again."""
    print(f"creating {folder} ...", file=sys.stderr, flush=True)
    steps = [[shutil.which("python3") or sys.executable, "-m", "venv", str(folder)],
             *install_steps]
    try:
        for step in steps:
            subprocess.run(step, check=True, capture_output=True, text=True,
                           timeout=BUILD_TIMEOUT_S)
        (folder / ".gitignore").write_text("*\n")
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def ensure(folder: Path, install_steps: list[list[str]], probe: str,
           env: dict[str, str], timeout: float = 300) -> tuple[Path | None, str]:
    """(python of the venv, "") once the `probe` statement runs there, else (None, why).

    `install_steps` may refer to the venv's python as `venv_python(folder)`.
    """
    python = venv_python(folder)
    try:
        if not python.exists():
            build(folder, install_steps)
        subprocess.run([str(python), "-c", probe], check=True, capture_output=True, text=True,
                       timeout=timeout, env=env)
    except subprocess.CalledProcessError as exc:
        tail = " | ".join((exc.stderr or exc.stdout or "").strip().splitlines()[-2:])
        return None, f"`{' '.join(exc.cmd[:5])} ...` failed: {tail}"
    except (OSError, subprocess.TimeoutExpired) as exc:
        return None, str(exc)
    return python, ""
