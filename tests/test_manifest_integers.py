"""Integers too long for Python to read or print, in a manifest: one error naming the manifest,
the key path and the line (Python's own error names neither)."""

from __future__ import annotations

from pathlib import Path

import pytest

from geodt.core.parsing import MAX_INT_DIGITS, _int_digits
from geodt.dataset.errors import ManifestError
from geodt.dataset.manifest import load_manifest, parse_manifest
from tests.conftest import cli_error

BIG = "7" * 5000
ENTRY = """datasets:
  - id: car-run
    path: car.hdf5
    format: hdf5
    env_id: SafetyCarRun-v0
    robot: car
    task: run
    content_hash: {hash}
    episodes: {episodes}
    transitions: 200
    obs_dim: 7
    act_dim: 2
    kappa: 10.0
    reward_range: [0.0, {high}]
"""


def _entry(episodes: str = "2", high: str = "1.0") -> str:
    return ENTRY.format(hash="0" * 64, episodes=episodes, high=high)


# Each place a long integer can stand: (manifest text, key path, line).
FORMS = {
    "top-level value": (f"version: {BIG}\n", "version", 1),
    "entry field": (_entry(episodes=BIG), "datasets[0].episodes", 9),
    "list element": (_entry(high=BIG), "datasets[0].reward_range[1]", 14),
    "other section": (f"version: 1\ntrain:\n  schedule:\n    steps: -{BIG}\n",
                      "train.schedule.steps", 4),
    "hexadecimal": (f"version: 1\nmodel:\n  seed: 0x{'f' * 4000}\n", "model.seed", 3),
    "with separators": (f"version: 1\nmodel:\n  seed: 1_{BIG}\n", "model.seed", 3),
    "explicit key": (f"version: 1\ntrain:\n  ? {BIG}\n  : 3\n", "train.777", 3),
    "behind an alias": (f"version: 1\nmodel: {{seed: &s {BIG}}}\ntrain: {{seed: *s}}\n",
                        "model.seed", 2),
}


@pytest.mark.parametrize("form", list(FORMS))
def test_a_long_integer_is_refused_naming_key_and_line(form: str) -> None:
    text, key, line = FORMS[form]
    with pytest.raises(ManifestError) as excinfo:
        parse_manifest(text, Path("m.yaml"))
    assert excinfo.value.path == "m.yaml"
    assert excinfo.value.key is not None and excinfo.value.key.startswith(key)
    assert excinfo.value.reason.startswith(f"line {line}: an integer of about ")
    assert f"more than {MAX_INT_DIGITS} digits are not read" in excinfo.value.reason


def test_the_commands_print_it_in_one_line(tmp_path: Path) -> None:
    manifest = tmp_path / "m.yaml"
    manifest.write_text(_entry(episodes=BIG))
    cli_error(["dataset", "stats", "--manifest", manifest], f"error: {manifest}: "
              "datasets[0].episodes: line 9: an integer of about 5000 digits")
    cli_error(["dataset", "split", "--manifest", manifest], "datasets[0].episodes: line 9")
    with pytest.raises(ManifestError, match="datasets\\[0\\].episodes"):
        load_manifest(manifest)


def test_integers_up_to_the_bound_still_load() -> None:
    long = "9" * MAX_INT_DIGITS
    parsed = parse_manifest(f"version: 1\nmodel:\n  seed: {long}\n  hex: 0x{'f' * 100}\n",
                            Path("m.yaml"))
    assert parsed.sections["model"] == {"seed": int(long), "hex": 16 ** 100 - 1}


@pytest.mark.parametrize("text,value", [("12345", 12345), ("-1_000", -1000), ("0x" + "f" * 30,
                         16 ** 30 - 1), ("0b" + "1" * 70, 2 ** 70 - 1), ("0777", 0o777),
                         ("1:20:30", 4830), ("0", 0)])
def test_digit_bound_is_never_below_the_value(text: str, value: int) -> None:
    digits = len(str(abs(value)))
    assert digits <= _int_digits(text) <= digits + 1
