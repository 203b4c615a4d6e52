"""The distribution installs one import name, `geodt`, and `python -m geodt` is the CLI."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PIPELINE = ("core", "collect", "dataset", "train", "evaluate", "report", "study")
BUILD_WHEEL = """
import sys
from setuptools import build_meta
print(build_meta.build_wheel(sys.argv[1]))
"""


def source_copy(folder: Path) -> Path:
    """The repository's files as git tracks them (plus new, unignored ones), copied to `folder`:
    a build there cannot pick up an earlier build's leftovers."""
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                            cwd=REPO, capture_output=True, text=True, check=True).stdout
    for name in listed.splitlines():
        if (REPO / name).is_file():
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, folder / name)
    return folder


def build_wheel(out: Path) -> Path:
    """Build the project's wheel into `out` with the installed setuptools (no download)."""
    source = source_copy(out / "source")
    done = subprocess.run([sys.executable, "-c", BUILD_WHEEL, str(out)], cwd=source,
                          capture_output=True, text=True, check=True)
    return out / done.stdout.strip().splitlines()[-1]


def test_the_wheel_installs_only_the_geodt_name(tmp_path: Path) -> None:
    wheel = build_wheel(tmp_path)
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        info = next(n for n in names if n.endswith(".dist-info/top_level.txt"))
        top_level = archive.read(info).decode().split()
        entry_points = archive.read(info.replace("top_level.txt", "entry_points.txt")).decode()
    installed = {name.split("/", 1)[0] for name in names if ".dist-info/" not in name}
    assert installed == {"geodt"}
    assert top_level == ["geodt"]
    assert "geodt = geodt.cli:app" in entry_points
    modules = set(names)
    assert {"geodt/cli.py", "geodt/__main__.py"} <= modules
    assert all(f"geodt/{package}/__init__.py" in modules for package in PIPELINE)
    assert "geodt/train/models/geodt.py" in modules and "geodt/dataset/formats/hdf5.py" in modules
    assert not any(name.startswith(("geodt/tests/", "geodt/benchmarks/")) for name in names)


def test_every_package_folder_is_in_the_wheel_list() -> None:
    """A new subpackage folder must be named in pyproject.toml's `packages`, or the wheel
    silently lacks it."""
    text = (REPO / "pyproject.toml").read_text()
    folders = sorted(str(p.parent.relative_to(REPO)).replace("/", ".")
                     for package in PIPELINE for p in (REPO / package).rglob("__init__.py"))
    assert folders and all(f'"geodt.{folder}"' in text for folder in folders)


def test_python_dash_m_geodt_runs_the_command_line(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "geodt", "--help"], cwd=tmp_path,
                          capture_output=True, text=True)
    assert done.returncode == 0
    assert "Usage: geodt" in done.stdout and "collect" in done.stdout
