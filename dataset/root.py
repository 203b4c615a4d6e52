"""The data root: where relative dataset paths (in manifests, under a sweep's default folder)
live. It imports nothing heavy, so the command line reads it at startup."""

from __future__ import annotations

import os
from pathlib import Path

DATA_ROOT_ENV = "GEODT_DATA"
DEFAULT_DATA_ROOT = "data"


def data_root() -> Path:
    """Where relative dataset paths live: `$GEODT_DATA`, else `./data`."""
    return Path(os.environ.get(DATA_ROOT_ENV) or DEFAULT_DATA_ROOT)
