"""The ``riftd`` command line: one subcommand per module in ``riftd.cli.commands``.

Each command module exposes ``add_parser(subparsers)``, which registers its parser and sets
``func`` to a callable taking the parsed arguments and returning an exit code. ``COMMANDS`` names
them (a :class:`riftd.core.registry.Registry`): adding a command is one module and one line there.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Protocol, TypeAlias, TypeGuard

from riftd import __version__
from riftd.core.errors import UserError
from riftd.core.registry import Registry, is_callable

#: What ``add_parser`` is given: the subcommands of a parser (``riftd``'s own, or ``riftd bench``'s).
Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"


class AddParser(Protocol):
    """A command module's ``add_parser``: adds the command's parser (with ``func`` set) to ``sub``."""

    def __call__(self, sub: Subparsers, /) -> object: ...


def is_add_parser(obj: object) -> TypeGuard[AddParser]:
    return is_callable(obj)


def _command(name: str) -> tuple[str, str]:
    return name, f"riftd.cli.commands.{name}:add_parser"


#: The subcommands, in the order shown in --help.
COMMANDS: Registry[AddParser] = Registry(
    "command",
    is_add_parser,
    "an add_parser(subparsers) function",
    [
        _command("run"),
        _command("replay"),
        _command("record"),
        _command("dump"),
        _command("render"),
        _command("scene"),
        _command("bench"),
        _command("ctl"),
        _command("watch"),
        _command("doctor"),
        _command("hil"),
        _command("sim"),
        _command("view"),  # the Rerun viewer (the `view` extra)
    ],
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
        COMMANDS.get(name)(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if not callable(func):
        parser.print_help()
        return 2
    from riftd.core.logs import setup_logging

    setup_logging(verbosity=int(args.verbose), json_lines=bool(args.log_json))
    try:
        return int(func(args) or 0)
    except UserError as exc:
        print(f"riftd {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # Output piped into `head` and closed: not an error worth a traceback.
        logging.getLogger("riftd").debug("broken pipe on stdout")
        return 0
