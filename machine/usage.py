"""The one exit-2 path of every command line of the project (``hil`` and the ``python -m`` tools of the lower
packages): a bad option or value is one line ``PROG: error: MESSAGE`` on stderr and exit status 2."""

from __future__ import annotations

import argparse
import sys


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (argparse's usage block is left to ``-h``)."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)
