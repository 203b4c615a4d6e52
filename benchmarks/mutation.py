"""Mutation testing: how many small changes to each core module its own tests catch.

    .venv/bin/python benchmarks/mutation.py [--modules core/parsing.py,core/names.py]
        [--max-mutants 50] [--seed 0] [--timeout 60] [--out FILE] [--estimate]
        [--with-untracked] [--keep]

Cosmic Ray (`pip install -e '.[bench]'`, or `pip install 'cosmic-ray>=8.7,<9'`) makes mutants of
one module at a time (an operator, a comparison, a number, a boolean changed: one change per
mutant) and runs that module's targeted tests (`MODULES` below) against each. A mutant is
killed when the tests fail, survives when they pass, and times out when they run past
`--timeout` seconds (a timeout counts as caught). score = (killed + timeout) / (killed +
survived + timeout); mutants that could not be tested (an error starting the tests) are named
under the table and left out of the score.

The working tree is never touched: the files `git ls-files` lists are copied, as they are on disk
now, into a temporary folder (`--with-untracked`: new files git does not ignore too), mutated
and tested there. That folder is imported as `geodt` through a link `<tmp>/import/geodt` put
first on PYTHONPATH (checked before any test runs), so the editable install of this tree is not
what the tests import.

One mutant is tested at a time (Cosmic Ray's local distributor), each test process with one
BLAS/OpenMP thread: a run uses one core. The unmutated tests run first in the copy; a module
whose tests fail there is reported and skipped (every mutant would look killed). The expected
time printed before each module is mutants x the unmutated run's seconds: killed mutants stop at
the first failing test (`pytest -x`), so it is an upper figure unless mutants time out.
`--max-mutants N` tests N of a module's mutants, drawn with `--seed` from the mutants sorted by
position and operator, so the same source and seed give the same sample. `--estimate` only
counts the mutants and times the unmutated tests.
"""

from __future__ import annotations

import argparse
import os
import platform
import random
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import NoReturn

ROOT = Path(__file__).resolve().parent.parent

# Module (path in the tree) -> the pytest arguments of the tests that cover it. The selections
# leave out tests that start several processes side by side (the sweep's `jobs=2` runs, env
# workers), so a run stays on one core.
MODULES: dict[str, tuple[str, ...]] = {
    "evaluate/runner.py": ("tests/test_eval.py", "tests/test_eval_targets.py",
                           "-k", "not probe and not env_workers"),
    "evaluate/rollout.py": (
        "tests/test_eval.py", "tests/test_model_inputs.py",
        "-k", "windows or rollout or conditioning or cost_to_go or prompt_context"
              " or reproducible or eval_split"),
    "collect/sweep.py": (
        "tests/test_collect.py", "tests/test_recipe.py",
        "-k", "grid or cell or cap or run_ids or default_jobs or limits_its_cost or config_checks"
              " or summary_groups or plateau or warmup or release or buffer or length"
              " or merges_filters"),
    "train/data.py": (
        "tests/test_train.py", "tests/test_model_inputs.py", "tests/test_augment.py",
        "-k", "wrong_entry or batches_mix or train_table or missing_data or training_batches"
              " or eval_split or state_norm or multitask_data"),
    "train/models/cpq.py": ("tests/test_step_models.py", "-k", "cpq"),
    **{f"train/models/{name}.py": ("tests/test_baselines.py", "-k",
                                   "not real_data and not resume and not report")
       for name in ("lspc", "fisor", "o3srl", "softmod", "td3bc")},
    "dataset/hashing.py": ("tests/test_hashing.py", "tests/test_fetch_manifest.py"),
    "core/names.py": ("tests/test_manifest.py", "-k", "name or id"),
    "dataset/manifest.py": ("tests/test_manifest.py", "tests/test_manifest_integers.py"),
    "report/load.py": ("tests/test_report.py",),
    "core/parsing.py": (
        "tests/test_config_validation.py", "tests/test_manifest_integers.py",
        "tests/test_hostile.py", "tests/test_eval.py::test_parse_sweep",
        "-k", "not test_hostile.py or yaml or nested or twice"),
}
TAIL_LINES = 15


def fail(message: str) -> NoReturn:
    """Print one error line and exit 2 (refused input or a setup that cannot work)."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modules", default=",".join(MODULES),
                        help="comma-separated module paths (default: all of MODULES)")
    parser.add_argument("--max-mutants", type=int, default=None,
                        help="test at most N mutants per module, drawn with --seed")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=None,
                        help="seconds per mutant (default: 3 x the unmutated run + 30)")
    parser.add_argument("--out", type=Path, default=None, help="write the table as Markdown")
    parser.add_argument("--estimate", action="store_true",
                        help="count mutants and time the unmutated tests; test no mutant")
    parser.add_argument("--with-untracked", action="store_true",
                        help="copy the files git neither tracks nor ignores too (new files)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary copy")
    args = parser.parse_args(argv)
    args.modules = [m.strip() for m in args.modules.split(",") if m.strip()]
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown or not args.modules:
        fail(f"--modules: {', '.join(unknown) or 'none given'}; expected some of "
             f"{', '.join(MODULES)}")
    if args.max_mutants is not None and args.max_mutants < 1:
        fail(f"--max-mutants: {args.max_mutants}; expected an integer >= 1")
    if args.timeout is not None and not args.timeout > 0:
        fail(f"--timeout: {args.timeout}; expected seconds > 0")
    return args


def cosmic_ray_version() -> str:
    """The installed Cosmic Ray's version; exits with how to install it when it is missing."""
    try:
        from importlib.metadata import version

        import cosmic_ray  # noqa: F401
    except ImportError:
        fail(f"cosmic-ray is not installed in {sys.prefix}: run "
             f"`{sys.executable} -m pip install -e '.[bench]'` (or 'cosmic-ray>=8.7,<9')")
    return version("cosmic-ray")


def copy_tracked(dest: Path, untracked: bool) -> int:
    """Copy the files git tracks (and with `untracked` those it neither tracks nor ignores), as
    they are on disk, to `dest`; returns how many."""
    more = ["--others", "--exclude-standard"] if untracked else []
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", *more], cwd=ROOT,
                            capture_output=True, check=True)
    count = 0
    for name in listed.stdout.decode().split("\0"):
        source = ROOT / name
        if not name or not (source.is_file() or source.is_symlink()):
            continue  # deleted in the working tree (or a submodule folder)
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, target, follow_symlinks=False)
        count += 1
    return count


def test_environment(link_dir: Path) -> dict[str, str]:
    """Environment of the test processes: the copy first on PYTHONPATH, one thread each."""
    from geodt.collect.workers import worker_threads

    path = os.pathsep.join(p for p in (str(link_dir), os.environ.get("PYTHONPATH")) if p)
    return {**os.environ, **worker_threads(1), "PYTHONPATH": path,
            "PYTHONDONTWRITEBYTECODE": "1"}


def check_imports_copy(tree: Path, env: dict[str, str], link: Path) -> str:
    """Exit unless `import geodt` in `tree` with `env` finds the copy; returns the file found."""
    code = "import geodt.core.names as m; print(m.__file__)"
    probe = subprocess.run([sys.executable, "-c", code], cwd=tree, env=env, capture_output=True,
                           text=True)
    found = probe.stdout.strip()
    if probe.returncode != 0 or Path(found).parent.parent != link:
        fail(f"the copy is not what `import geodt` finds: got {found or probe.stderr.strip()!r}, "
             f"expected a file under {link}")
    return found


def test_command(pytest_args: tuple[str, ...], basetemp: Path) -> str:
    """The command Cosmic Ray runs per mutant (it splits it with shlex)."""
    return shlex.join([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                       f"--basetemp={basetemp}", *pytest_args])


def run_unmutated(command: str, tree: Path, env: dict[str, str]) -> tuple[bool, float, str]:
    """(passed, seconds, last lines of output) of the tests on the unmutated copy."""
    start = time.perf_counter()
    done = subprocess.run(shlex.split(command), cwd=tree, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-TAIL_LINES:])
    return done.returncode == 0, seconds, tail


def write_config(path: Path, module: str, command: str, timeout: float) -> None:
    """Cosmic Ray's configuration for one module."""
    from cosmic_ray.config import ConfigDict, serialize_config

    config = ConfigDict({"module-path": module, "timeout": timeout, "excluded-modules": [],
                         "test-command": command, "distributor": {"name": "local"}})
    path.write_text(serialize_config(config))


def cosmic_ray(tree: Path, env: dict[str, str], *args: str) -> None:
    """Run one `cosmic-ray` command in the copy; exit with its output when it fails."""
    done = subprocess.run([sys.executable, "-m", "cosmic_ray.cli", *args], cwd=tree, env=env,
                          capture_output=True, text=True)
    if done.returncode != 0:
        fail(f"cosmic-ray {args[0]} exited {done.returncode}: {done.stderr.strip()[-2000:]}")


def sort_key(item) -> tuple:
    """Order of a work item that does not depend on its random job id."""
    [mutation] = item.mutations
    return (str(mutation.module_path), tuple(mutation.start_pos), mutation.operator_name,
            mutation.occurrence)


def sample(session: Path, max_mutants: int | None, seed: int) -> tuple[int, int]:
    """Mark all but `max_mutants` mutants (drawn with `seed`) skipped: (total, to test)."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    with use_db(session, WorkDB.Mode.open) as db:
        items = sorted(db.pending_work_items, key=sort_key)
        if max_mutants is None or max_mutants >= len(items):
            return len(items), len(items)
        chosen = {item.job_id for item in random.Random(seed).sample(items, max_mutants)}
        skipped = [item.job_id for item in items if item.job_id not in chosen]
        db.set_multiple_results(skipped, WorkResult(worker_outcome=WorkerOutcome.SKIPPED,
                                                    output="not in the sample"))
        return len(items), max_mutants


@dataclass
class Row:
    """One module's outcome."""

    module: str
    total: int = 0
    tested: int = 0
    killed: int = 0
    survived: int = 0
    timeout: int = 0
    untested: int = 0
    seconds: float = 0.0
    note: str = ""

    def score(self) -> str:
        caught, judged = self.killed + self.timeout, self.killed + self.survived + self.timeout
        return f"{100 * caught / judged:.1f}%" if judged else "-"

    def mutants(self) -> str:
        return str(self.tested) if self.tested == self.total else f"{self.tested} of {self.total}"


def execute(tree: Path, env: dict[str, str], config: Path, session: Path, row: Row) -> None:
    """Test the session's pending mutants, printing progress each minute."""
    from cosmic_ray.work_db import WorkDB, use_db

    start = time.perf_counter()
    args = [sys.executable, "-m", "cosmic_ray.cli", "exec", str(config), str(session)]
    with subprocess.Popen(args, cwd=tree, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True) as proc:
        while True:
            try:
                _, err = proc.communicate(timeout=60)
                break
            except subprocess.TimeoutExpired:
                with use_db(session, WorkDB.Mode.open) as db:
                    done = db.num_results - (row.total - row.tested)
                print(f"  {row.module}: {done}/{row.tested} mutants tested, "
                      f"{time.perf_counter() - start:.0f} s", file=sys.stderr)
    row.seconds = time.perf_counter() - start
    if proc.returncode != 0:
        fail(f"cosmic-ray exec exited {proc.returncode}: {err.strip()[-2000:]}")


def tally(session: Path, row: Row) -> list[str]:
    """Count the outcomes into `row`; returns a description of each survivor."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    survivors = []
    with use_db(session, WorkDB.Mode.open) as db:
        done = sorted(db.completed_work_items, key=lambda pair: sort_key(pair[0]))
    for item, result in done:
        if result.worker_outcome == WorkerOutcome.SKIPPED:
            continue
        if result.worker_outcome != WorkerOutcome.NORMAL:
            row.untested += 1
        elif result.test_outcome == TestOutcome.SURVIVED:
            row.survived += 1
            [mutation] = item.mutations
            changed = [line for line in (result.diff or "").splitlines()
                       if line[:1] in "+-" and line[:3] not in ("+++", "---")]
            survivors.append(f"{mutation.module_path}:{mutation.start_pos[0]} "
                             f"{mutation.operator_name}: {' / '.join(changed)}")
        elif result.test_outcome == TestOutcome.KILLED:
            # Cosmic Ray reports a run past the timeout as killed with this output.
            if result.output == "timeout":
                row.timeout += 1
            else:
                row.killed += 1
        else:
            row.untested += 1
    return survivors


def minutes(seconds: float) -> str:
    """A duration as seconds, minutes or hours, whichever reads best."""
    if seconds >= 7200:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def run_module(module: str, args: argparse.Namespace, tree: Path, work: Path,
               env: dict[str, str]) -> Row:
    """Count, sample and (unless --estimate) test one module's mutants."""
    row = Row(module)
    name = module.replace("/", "_").removesuffix(".py")
    command = test_command(MODULES[module], work / "pytest" / name)
    passed, unmutated, tail = run_unmutated(command, tree, env)
    timeout = args.timeout or round(3 * unmutated + 30)
    config, session = work / f"{name}.toml", work / f"{name}.sqlite"
    write_config(config, module, command, timeout)
    cosmic_ray(tree, env, "init", str(config), str(session))
    row.total, row.tested = sample(session, args.max_mutants, args.seed)
    print(f"{module}: {row.total} mutants, testing {row.tested}; unmutated tests "
          f"{unmutated:.1f} s, so about {minutes(row.tested * unmutated)} expected "
          f"({minutes(row.total * unmutated)} for all {row.total}); timeout {timeout:g} s",
          file=sys.stderr)
    row.seconds = unmutated
    if not passed:
        row.tested, row.note = 0, "unmutated tests fail: skipped"
        print(f"  {module}: the unmutated tests fail in the copy, skipped:\n{tail}",
              file=sys.stderr)
        return row
    if args.estimate:
        return row
    execute(tree, env, config, session, row)
    for line in tally(session, row):
        print(f"  survived: {line}", file=sys.stderr)
    if row.untested:
        row.note = f"{row.untested} not tested (the test command could not run)"
    return row


def header(args: argparse.Namespace, version: str, copied: int) -> list[str]:
    sample_note = (f"at most {args.max_mutants} mutants per module (seed {args.seed})"
                   if args.max_mutants else "every mutant")
    timeout = f"{args.timeout:g} s" if args.timeout else "3 x the unmutated run + 30 s"
    files = "files (tracked and new)" if args.with_untracked else "tracked files"
    return [f"- date: {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC; machine: nproc "
            f"{os.cpu_count()}, Python {platform.python_version()}, cosmic-ray {version}, "
            f"one mutant at a time",
            f"- {copied} {files} copied; {sample_note}; timeout per mutant {timeout}; "
            f"load average {os.getloadavg()[0]:.2f}"]


def markdown(rows: list[Row], args: argparse.Namespace, lines: list[str]) -> str:
    """The results (or, with --estimate, the expected times) as Markdown."""
    if args.estimate:
        out = ["| module | mutants | unmutated tests (s) | expected, sample | expected, all |",
               "|---|---|---|---|---|"]
        out += [f"| {r.module} | {r.mutants()} | {r.seconds:.1f} | "
                f"{minutes(r.tested * r.seconds)} | {minutes(r.total * r.seconds)} |"
                for r in rows]
    else:
        out = ["| module | mutants | killed | survived | timeout | score |",
               "|---|---|---|---|---|---|"]
        out += [f"| {r.module} | {r.mutants()} | {r.killed} | {r.survived} | {r.timeout} | "
                f"{r.score()} |" for r in rows]
    notes = [f"- {r.module}: {r.note}" for r in rows if r.note]
    tests = [f"- {r.module}: `pytest {shlex.join(MODULES[r.module])}`" for r in rows]
    blocks = [lines, out, notes, ["Tests per module:", *tests]]
    return "\n\n".join("\n".join(block) for block in blocks if block) + "\n"


def main(argv: list[str]) -> None:
    args = parse_args(argv)
    version = cosmic_ray_version()
    work = Path(tempfile.mkdtemp(prefix="geodt-mutation-"))
    try:
        tree, link = work / "tree", work / "import" / "geodt"
        copied = copy_tracked(tree, args.with_untracked)
        link.parent.mkdir()
        (work / "pytest").mkdir()  # each module's --basetemp goes in here
        link.symlink_to(tree, target_is_directory=True)
        env = test_environment(link.parent)
        print(f"copy: {copied} files in {tree}; geodt imported from "
              f"{check_imports_copy(tree, env, link)}", file=sys.stderr)
        lines = header(args, version, copied)
        rows = [run_module(module, args, tree, work, env) for module in args.modules]
    finally:
        if args.keep:
            print(f"kept: {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)
    text = markdown(rows, args, lines)
    print(text, end="")
    if args.out is not None:
        from geodt.core.atomic import write_text_atomic

        write_text_atomic(args.out, text)
        print(f"written: {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1:])
