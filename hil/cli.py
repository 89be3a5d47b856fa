"""The ``hil`` command: the bench's front door."""

from __future__ import annotations

import argparse
import sys

from hil.params import ParameterError


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="hil", description="Hardware-in-the-loop bench for digital hydraulics "
                                 "(DHPMS + DVS two-cylinder boom, Karvonen 2016).")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.add_parser("demo", help="plant demonstration: DHPMS pumping, fixed DVS valve schedule, energies",
                   add_help=False)
    sub.add_parser("params", help="list the parameter files and where their values come from")
    if not argv:
        ap.print_help()
        return 2
    ns, rest = ap.parse_known_args(argv[:1])
    try:
        if ns.command == "demo":
            from hil import demo
            return demo.main(argv[1:])
        if ns.command == "params":
            from hil import params
            for name in params.files():
                print(name)
            return 0
    except ParameterError as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 2
    ap.print_help()
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
