"""The ``riftd`` command line: one subcommand per module in ``riftd.cli.commands``.

Each command module exposes ``add_parser(subparsers)``, which registers its parser and sets
``func`` to a callable taking the parsed arguments and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from riftd import __version__
from riftd.core.errors import UserError

# Order is the order shown in --help.
COMMANDS = (
    "run",
    "replay",
    "record",
    "dump",
    "render",
    "scene",
    "bench",
    "ctl",
    "watch",
    "doctor",
    "hil",
    "sim",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="riftd",
        description="Oculus Rift DK2 tracking and lens-matched raycasting service.",
    )
    parser.add_argument("--version", action="version", version=f"riftd {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("--log-json", action="store_true", help="log one JSON object per line")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"riftd.cli.commands.{name}")
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from riftd.core.logs import setup_logging

    setup_logging(verbosity=args.verbose, json_lines=args.log_json)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"riftd {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # Output piped into `head` and closed: not an error worth a traceback.
        logging.getLogger("riftd").debug("broken pipe on stdout")
        return 0
