"""What the command modules share about their arguments: the type ``add_parser`` is handed, the type of
the function each parser runs, and that function for a command group run without its subcommand.

Each command reads its ``argparse.Namespace`` once, into a typed dataclass of its own, and passes that on.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TypeAlias

#: What ``add_parser(sub)`` receives: the ``add_subparsers()`` of the parser above.
Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"
#: A parser's ``func``: the parsed arguments in, the exit status out.
Handler: TypeAlias = Callable[[argparse.Namespace], int]


def show_help(parser: argparse.ArgumentParser) -> Handler:
    """The ``func`` of a command group given no subcommand: its help, exit status 2."""

    def run(ns: argparse.Namespace) -> int:
        parser.print_help()
        return 2

    return run
