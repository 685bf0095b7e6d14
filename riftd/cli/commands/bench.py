"""`riftd bench ...`: benchmarks that print figures and write reports (never timed asserts in tests).

Each benchmark is a module in ``riftd.cli.bench`` exposing ``add_parser(subparsers)``, named in
``BENCHES`` (a :class:`riftd.core.registry.Registry`, in the order ``riftd bench --help`` lists them):
adding one is one module and one line there.
"""

from __future__ import annotations

import argparse

from riftd.cli.main import AddParser, Subparsers, is_add_parser
from riftd.core.registry import Registry


def _bench(name: str) -> tuple[str, str]:
    return name, f"riftd.cli.bench.{name}:add_parser"


BENCHES: Registry[AddParser] = Registry(
    "benchmark",
    is_add_parser,
    "an add_parser(subparsers) function",
    [
        _bench("ingest"),
        _bench("fusion"),
        _bench("rays"),
        _bench("render"),
        _bench("serve"),
        _bench("latency"),
        _bench("shm"),
        _bench("governor"),
        _bench("bvh"),
        _bench("chaos"),
    ],
)


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "bench", help="benchmarks: ingest, fusion, rays, render, serve, latency, bvh, governor, shm, chaos"
    )
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    for name in BENCHES:
        BENCHES.get(name)(bsub)

    def show_help(args: argparse.Namespace) -> int:
        p.print_help()
        return 2

    p.set_defaults(func=show_help)
