"""Pose outputs: pipeline observers that send the newest pose to another program.

``--output SCHEME:HOST:PORT[?rate=HZ]`` (repeatable) on `riftd run` and `riftd replay`. Each output
sends from a thread of its own, at most ``rate`` times a second (default 60), the newest pose only;
the pipeline never waits for it. HOST defaults to 127.0.0.1: riftd sends to loopback unless the user
names another address. Adding an output is one module with ``DEFAULT_PORT``, ``encode(pose) -> bytes``
and ``OUTPUT = PoseOutput(DEFAULT_PORT, encode)``, plus one line in ``OUTPUTS``. See docs/outputs.md.
"""

from __future__ import annotations

import argparse
import re
import sys
import urllib.parse
from typing import TypeGuard

from riftd.core.errors import UserError
from riftd.core.registry import Registry
from riftd.outputs.base import MAX_RATE_HZ, HeadPosition, OutputSink, OutputTarget, PoseOutput, PoseSender


def _is_output(obj: object) -> TypeGuard[PoseOutput]:
    return isinstance(obj, PoseOutput)


#: scheme -> the output module's ``OUTPUT``.
OUTPUTS: Registry[PoseOutput] = Registry(
    "output",
    _is_output,
    "a riftd.outputs.base.PoseOutput",
    [
        ("opentrack", "riftd.outputs.opentrack:OUTPUT"),  # OpenTrack "UDP over network" input, yaw/pitch/roll
        ("osc", "riftd.outputs.osc:OUTPUT"),  # Open Sound Control /riftd/pose t qw qx qy qz
        ("vrpn", "riftd.outputs.vrpn:OUTPUT"),  # a VRPN server: vrpn_Tracker "Tracker0", Pos_Quat
    ],
)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_RATE_HZ = 60.0

__all__ = [
    "OUTPUTS",
    "HeadPosition",
    "OutputSink",
    "OutputTarget",
    "PoseOutput",
    "PoseSender",
    "add_output_flag",
    "open_output",
    "open_outputs",
    "parse_output",
    "report_outputs",
]

_HOST_PORT = re.compile(r"^(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:\[\]]*))(?::(?P<port>[^:]*))?$")


def parse_output(spec: str) -> OutputTarget:
    """``opentrack:HOST:PORT?rate=60``; HOST and PORT may be left out (``opentrack:``, ``osc::9001``,
    ``vrpn``); a lone number is the port (``vrpn:3883``)."""
    scheme, colon, rest = spec.partition(":")
    scheme, _, bare_query = scheme.partition("?")
    scheme = scheme.lower()
    if not colon and scheme in OUTPUTS:  # `vrpn`, `vrpn?name=Head`
        rest = "?" + bare_query if bare_query else ""
    elif not colon or bare_query or scheme not in OUTPUTS:
        known = ", ".join(f"{s}:HOST:PORT" for s in sorted(OUTPUTS))
        raise UserError(f"--output {spec!r}: unknown output; known: {known}")
    where, _, query = rest.partition("?")
    m = _HOST_PORT.match(where)
    if m is None:
        raise UserError(f"--output {spec!r}: expected {scheme}:HOST:PORT (IPv6 as [ADDR]:PORT)")
    host = m.group("v6") or m.group("host") or DEFAULT_HOST
    port_text = m.group("port")
    if port_text is None and m.group("host") and m.group("host").isdigit():
        host, port_text = DEFAULT_HOST, m.group("host")
    try:
        port = int(port_text) if port_text else OUTPUTS.get(scheme).default_port
    except ValueError:
        raise UserError(f"--output {spec!r}: port must be a number, got {port_text!r}") from None
    lowest = 0 if OUTPUTS.get(scheme).serve is not None else 1  # a server may listen on any free port
    if not lowest <= port < 65536:
        raise UserError(f"--output {spec!r}: port must be {lowest}..65535, got {port}")
    params = dict(urllib.parse.parse_qsl(query, keep_blank_values=True))
    takes = ("rate", *OUTPUTS.get(scheme).params)
    unknown = sorted(set(params) - set(takes))
    if unknown:
        raise UserError(
            f"--output {spec!r}: unknown parameter {', '.join(unknown)} (it takes: {', '.join(takes)})"
        )
    try:
        rate = float(params.get("rate", DEFAULT_RATE_HZ))
    except ValueError:
        raise UserError(f"--output {spec!r}: rate must be a number of Hz, got {params['rate']!r}") from None
    if not 0 < rate <= MAX_RATE_HZ:
        raise UserError(f"--output {spec!r}: rate must be in (0, {MAX_RATE_HZ:g}] Hz, got {rate:g}")
    return OutputTarget(scheme, host, port, rate, spec, params)


def open_output(spec: str, head_position: HeadPosition | None = None) -> OutputSink:
    """``head_position``: the neck model's head position for an orientation, for outputs that report one."""
    target = parse_output(spec)
    kind = OUTPUTS.get(target.scheme)
    if kind.serve is not None:
        return kind.serve(target, head_position)  # refuses its own parameters and a port it cannot use
    try:
        return PoseSender(target, kind.encode)
    except OSError as exc:  # an unresolvable host name
        raise UserError(f"--output {spec!r}: cannot send to {target.host}:{target.port}: {exc}") from None


def open_outputs(specs: list[str] | None, head_position: HeadPosition | None = None) -> list[OutputSink]:
    """Every ``--output``; if one is refused, those already opened are closed again."""
    opened: list[OutputSink] = []
    try:
        for spec in specs or ():
            opened.append(open_output(spec, head_position))
    except BaseException:
        for out in opened:
            out.close()
        raise
    return opened


def report_outputs(outputs: list[OutputSink], prefix: str) -> None:
    """One line per output on stderr: what it sent and what it skipped (nothing goes uncounted)."""
    for out in outputs:
        st = out.stats()
        extra = "".join(
            f", {v} {k}" for k, v in st.items() if k not in ("received", "sent", "superseded", "errors")
        )
        print(
            f"{prefix}: output {out.name}: {st['sent']} poses sent, {st['superseded']} superseded by a newer "
            f"one, {st['errors']} send errors{extra}",
            file=sys.stderr,
        )


def add_output_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--output",
        action="append",
        metavar="SCHEME:HOST:PORT",
        help="send the pose to another program, repeatable: opentrack:127.0.0.1:4242 (OpenTrack 'UDP over "
        "network'), osc:127.0.0.1:9000 (/riftd/pose t qw qx qy qz), vrpn:127.0.0.1:3883 (a VRPN server, "
        "tracker Tracker0; docs/outputs.md); ?rate=HZ (default 60)",
    )
