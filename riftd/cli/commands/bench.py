"""`riftd bench ...`: benchmarks that print figures and write reports (never timed asserts in tests).

Each benchmark is a module in ``riftd.cli.bench`` exposing ``add_parser(subparsers)``.
"""

import importlib

BENCHES = ("ingest", "fusion", "rays", "render", "serve", "latency", "shm", "governor", "bvh", "chaos")


def add_parser(sub):
    p = sub.add_parser(
        "bench", help="benchmarks: ingest, fusion, rays, render, serve, latency, bvh, governor, shm, chaos"
    )
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    for name in BENCHES:
        try:
            module = importlib.import_module(f"riftd.cli.bench.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"riftd.cli.bench.{name}":
                raise
            continue
        module.add_parser(bsub)
    p.set_defaults(func=lambda args: p.print_help() or 2)
