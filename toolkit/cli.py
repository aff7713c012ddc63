"""The ``toolkit`` command. Each subcommand module provides ``register(subparsers)``."""

from __future__ import annotations

import argparse
import importlib
import sys

from ._atomic import write_failure
from .arguments import ToolkitArgumentParser, one_line
from .errors import ToolkitError

COMMAND_MODULES = ["toolkit.pipelines.commands", "toolkit.calibration.commands", "toolkit.export.commands",
                   "toolkit.viewer.commands"]


def build_parser() -> argparse.ArgumentParser:
    """The ``toolkit`` argument parser with every registered subcommand.

    Example:
        >>> args = build_parser().parse_args(["train", "scene.npz", "--out", "runs/x", "--steps", "10"])
        >>> args.command, args.steps, args.model
        ('train', 10, 'vanilla')
    """
    parser = ToolkitArgumentParser(prog="toolkit", description="Neural fields and NeRF: calibrate, capture, fit, train, render.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=ToolkitArgumentParser)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # optional command module not installed
                continue
            raise
        module.register(sub)
    return parser


def main(argv=None) -> int:
    """Run the ``toolkit`` command; returns its exit status (2 on a user error, printed on one line:
    a bad argument as well as a bad file, and an output the disk would not take: full, over quota,
    read-only, its folder removed; :func:`toolkit._atomic.write_failure`).

    Example:
        >>> main(["fit-image", "missing.png", "--out", "x"])   # prints "error: no such image: missing.png"
        2
        >>> main(["train", "scene.npz", "--out", "runs/x", "--steps", "-1"])   # "error: argument --steps: ..."
        2
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error, already printed on one line (2)
        return e.code if isinstance(e.code, int) else 2
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ToolkitError as e:
        print("error: " + one_line(e), file=sys.stderr)  # always one line
        return 2
    except Exception as e:  # a disk fault in writing an output is one line too; anything else is a bug
        failure = write_failure(e)
        if failure is None:
            raise
        print("error: " + one_line(f"{failure[0]}: {failure[1]} and run again"), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
