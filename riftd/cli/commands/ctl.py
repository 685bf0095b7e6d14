"""`riftd ctl METHOD [JSON-PARAMS]`: call one socket API method and print its result as JSON."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass

from riftd.cli.args import Subparsers
from riftd.core.errors import UserError


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "ctl",
        help="call a socket API method: riftd ctl pose '{\"at\": 1.5}'",
        description="Call one JSON-RPC method of a running riftd and print the result "
        "(docs/api.md lists the methods). With subscribe, print notifications.",
    )
    p.add_argument(
        "method",
        help="version, status, pose, stats, frames, config.get, config.set, recenter, "
        "snapshot, subscribe, unsubscribe",
    )
    p.add_argument("params", nargs="?", help="JSON object of named params, e.g. '{\"last\": 5}'")
    p.add_argument("--socket", metavar="PATH", help="socket path (default $XDG_RUNTIME_DIR/riftd/riftd.sock)")
    p.add_argument(
        "--count",
        type=int,
        default=0,
        metavar="N",
        help="with subscribe: stop after N notifications (default: until Ctrl-C)",
    )
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for an answer")
    p.set_defaults(func=run)


@dataclass(frozen=True)
class CtlArgs:
    method: str
    params: str | None
    socket: str | None
    count: int
    timeout: float

    @classmethod
    def read(cls, ns: argparse.Namespace) -> CtlArgs:
        return cls(ns.method, ns.params, ns.socket, ns.count, ns.timeout)


def parse_params(text: str | None) -> dict[str, object]:
    """The JSON-PARAMS argument: a JSON object of named parameters (UserError otherwise)."""
    if not text:
        return {}
    try:
        params: object = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"params are not JSON: {exc}") from None
    if not isinstance(params, dict):
        raise UserError("params must be a JSON object of named parameters, e.g. '{\"last\": 5}'")
    return {str(k): v for k, v in params.items()}


def run(ns: argparse.Namespace) -> int:
    from riftd.api.client import Client, RpcError

    args = CtlArgs.read(ns)
    params = parse_params(args.params)
    try:
        client = Client(args.socket, timeout=args.timeout)
    except ConnectionError as exc:
        raise UserError(str(exc)) from None
    with client:
        try:
            result: object = client.call(args.method, **params)
        except RpcError as exc:
            print(f"riftd ctl {args.method}: error {exc.code}: {exc.message}", file=sys.stderr)
            if exc.data is not None:
                print(json.dumps(exc.data, indent=2), file=sys.stderr)
            return 1
        print(json.dumps(result, indent=2))
        if args.method == "subscribe":
            client.sock.settimeout(None)
            n = 0
            for msg in client.notifications():
                print(json.dumps(msg, separators=(",", ":")), flush=True)
                n += 1
                if args.count and n >= args.count:
                    break
    return 0
