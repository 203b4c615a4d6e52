"""`python -m geodt`: the `geodt` command line."""

import sys

from geodt.cli import app

if __name__ == "__main__":
    sys.exit(app(prog_name="geodt"))
