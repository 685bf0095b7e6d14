"""`riftd bench chaos`: the daemon under a scripted mix of the attacks in docs/security.md.

The daemon (replay in a loop, rendering on unless ``--no-render``, the socket server) runs in this
process; a well-behaved client (``pose`` at ``--pose-hz``) and the attackers each run in a process of
their own. Each round is a quiet phase (the good client alone) followed by an attack phase (the good
client and every attacker), so quiet and attacked figures are interleaved and see the same machine.

Reported per phase: the good client's ``pose`` round trip (p50/p99/max) and its errors; for the whole
run: samples lost in the sensor path (``lost_in_pipeline``, which must stay 0), the daemon process's
peak resident memory (VmHWM of this process: pipeline, server and harness together; the render
process is separate), what the server refused and counted (its fault counts), and what each attacker
managed. ``--json`` prints one object; results.json goes to ``--out`` (written atomically).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import socket
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event
from pathlib import Path
from typing import Any

from riftd.cli.args import Subparsers
from riftd.cli.bench.daemon import bench_daemon
from riftd.cli.bench.hist import Histogram
from riftd.core.errors import UserError

ATTACKS = ("amplify", "pipeline", "churn", "garbage", "flood", "scene", "mesh", "spoof")
_FRAMES = b'{"jsonrpc":"2.0","id":%d,"method":"frames","params":{"last":1024}}'


def add_parser(bsub: Subparsers) -> None:
    p = bsub.add_parser("chaos", help="lost samples, a good client's p99 and peak RSS under scripted attacks")
    p.add_argument("--rounds", type=int, default=3, help="quiet/attack rounds, interleaved (default 3)")
    p.add_argument("--seconds", type=float, default=5.0, help="length of each phase (default 5)")
    p.add_argument("--pose-hz", type=float, default=100.0, help="the good client's pose rate (default 100)")
    p.add_argument("--attacks", default=",".join(ATTACKS), help=f"comma list of {', '.join(ATTACKS)}")
    p.add_argument("--no-render", action="store_true", help="replay without the raycaster")
    p.add_argument("--out", default="reports/bench-chaos", help="report folder (default reports/bench-chaos)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=run)


@dataclass(frozen=True)
class ChaosArgs:
    rounds: int
    seconds: float
    pose_hz: float
    attacks: list[str]
    render: bool
    out: Path
    json: bool

    @classmethod
    def read(cls, ns: argparse.Namespace) -> ChaosArgs:
        attacks = [a for a in str(ns.attacks).split(",") if a]
        args = cls(ns.rounds, ns.seconds, ns.pose_hz, attacks, not ns.no_render, Path(ns.out), ns.json)
        unknown = sorted(set(attacks) - set(ATTACKS))
        if unknown or args.rounds < 1 or args.seconds <= 0 or args.pose_hz <= 0:
            raise UserError(
                f"need --rounds >= 1, --seconds > 0, --pose-hz > 0, attacks from {ATTACKS} (got {unknown})"
            )
        return args


# ----------------------------------------------------------------------------- the processes


@dataclass(frozen=True)
class GoodResult:
    """The well-behaved client's round trips (histogram bins), errors and slowest answer."""

    bins: list[int]
    n: int
    errors: int
    max_s: float


@dataclass
class AttackResult:
    """What one attacker got done: actions (sent, connections) and refusals it saw."""

    attack: str
    actions: int = 0
    refused: int = 0


Result = GoodResult | AttackResult


def _good_client(path: str, seconds: float, hz: float, q: Queue[Result], ready: Event) -> None:
    """pose at ``hz`` on one connection it holds (as a well-behaved client does, connected before the
    attack starts); every round trip is recorded."""
    hist, errors, worst = Histogram(), 0, 0.0
    sock = socket.socket(socket.AF_UNIX)
    sock.settimeout(10.0)
    sock.connect(path)
    f = sock.makefile("rb")
    ready.set()
    deadline = time.perf_counter() + seconds
    period, next_t, i = 1.0 / hz, time.perf_counter(), 0
    while time.perf_counter() < deadline:
        next_t += period
        time.sleep(max(0.0, next_t - time.perf_counter()))
        i += 1
        t0 = time.perf_counter()
        try:
            sock.sendall(b'{"jsonrpc":"2.0","id":%d,"method":"pose"}\n' % i)
            line = f.readline()
        except OSError:
            line = b""
        dt = time.perf_counter() - t0
        hist.append(dt)
        worst = max(worst, dt)
        if not line or b'"error"' in line:
            errors += 1
    sock.close()
    q.put(GoodResult(hist.bins, hist.n, errors, worst))


def _connect(path: str) -> socket.socket | None:
    s = socket.socket(socket.AF_UNIX)
    s.settimeout(0.5)
    try:
        s.connect(path)
        return s
    except OSError:
        s.close()
        return None


def _amplify(path: str, deadline: float, scene: str, done: AttackResult, held: list[socket.socket]) -> None:
    """64 KB batches of frames{last: 1024}, never read."""
    line = b"[" + b",".join(_FRAMES % i for i in range(860)) + b"]\n"
    small = b"[" + b",".join(_FRAMES % i for i in range(60)) + b"]\n"
    for _ in range(4):
        s = _connect(path)
        if s is None:
            continue
        held.append(s)
        s.settimeout(0.05)
        for data in (line, small, small, small):
            try:
                s.sendall(data)
                done.actions += 1
            except OSError:
                break


def _pipeline(path: str, deadline: float, scene: str, done: AttackResult, held: list[socket.socket]) -> None:
    """Thousands of large requests line by line, never read."""
    data = b"".join(_FRAMES % i + b"\n" for i in range(4000))
    s = _connect(path)
    if s is None:
        return
    held.append(s)
    s.settimeout(0.2)
    sent = 0
    while sent < len(data) and time.perf_counter() < deadline:
        try:
            sent += s.send(data[sent : sent + 65536])
        except OSError:
            time.sleep(0.05)
    done.actions = sent


def _churn(path: str, deadline: float, scene: str, done: AttackResult, held: list[socket.socket]) -> None:
    """Connect and close as fast as possible."""
    while time.perf_counter() < deadline:
        s = socket.socket(socket.AF_UNIX)
        s.setblocking(False)
        try:
            s.connect(path)
            done.actions += 1
        except OSError:
            done.refused += 1
        s.close()


_GARBAGE = [
    b"\xff\xfe garbage",
    b'{"jsonrpc":"2.0","id":NaN,"method":"version"}',
    b'{"jsonrpc":"2.0","id":' + b"7" * 5000 + b',"method":"version"}',
    b"[" * 20000 + b"]" * 20000,
    b'{"jsonrpc":"2.0","id":1,"method":"pose","params":{"at":1' + b"0" * 400 + b"}}",
    b'{"jsonrpc":"2.0","id":1,"method":"subscribe","params":{"topic":[]}}',
    b'{"jsonrpc":"2.0","id":1,"method":"snapshot","params":{"path":"/etc/passwd"}}',
]


def _garbage(path: str, deadline: float, scene: str, done: AttackResult, held: list[socket.socket]) -> None:
    """Malformed, edge and oversize requests on one connection, replies read."""
    s = _connect(path)
    while s is not None and time.perf_counter() < deadline:
        try:
            for ln in _GARBAGE:
                s.sendall(ln + b"\n")
                s.recv(1 << 16)
                done.actions += 1
            s.sendall(b"x" * (1 << 17))  # over the line limit: refused and closed
        except OSError:
            pass
        s.close()
        done.refused += 1
        s = _connect(path)
    if s is not None:
        s.close()


def _flood(path: str, deadline: float, scene: str, done: AttackResult, held: list[socket.socket]) -> None:
    """As many idle connections as it can hold."""
    while time.perf_counter() < deadline and len(held) < 500:
        s = _connect(path)
        if s is None:
            done.refused += 1
            time.sleep(0.01)
            continue
        held.append(s)
        done.actions += 1


def _scene(path: str, deadline: float, scene: str, done: AttackResult, held: list[socket.socket]) -> None:
    """config.set with a FIFO, then /dev/zero as the scene."""
    s = _connect(path) if scene else None
    if s is None:
        return
    for target in (scene, "/dev/zero") * 10:
        req = {"jsonrpc": "2.0", "id": 1, "method": "config.set", "params": {"render.scene": target}}
        try:
            s.sendall(json.dumps(req).encode() + b"\n")
            s.settimeout(15)
            if b"error" in s.recv(1 << 16):
                done.refused += 1
            done.actions += 1
        except OSError:
            break
    s.close()


def _mesh(path: str, deadline: float, scene: str, done: AttackResult, held: list[socket.socket]) -> None:
    """config.set with hostile mesh scenes (made by ``_hostile_meshes``): side files that are devices,
    FIFOs or outside the model's folder, a node DAG, a 100,000-node chain, a lying accessor."""
    s = _connect(path) if scene else None
    if s is None:
        return
    targets = sorted(str(p) for p in (Path(scene).parent / "hostile").glob("*.toml"))
    while targets and time.perf_counter() < deadline:
        for target in targets:
            req = {"jsonrpc": "2.0", "id": 1, "method": "config.set", "params": {"render.scene": target}}
            try:
                s.sendall(json.dumps(req).encode() + b"\n")
                s.settimeout(30)
                if b"error" in s.recv(1 << 16):
                    done.refused += 1
                done.actions += 1
            except OSError:
                s.close()
                return
    s.close()


def _spoof(path: str, deadline: float, scene: str, done: AttackResult, held: list[socket.socket]) -> None:
    """Forged pose segments beside the real one (docs/security.md): open to others' writes, truncated,
    closed, of a writer that is gone; a PoseReader must refuse each (refused) and still read the
    daemon's own channel (actions count every try)."""
    from riftd.api import shm
    from riftd.api.pose_reader import PoseChannelError, PoseReader

    folder = Path(path).parent / "spoof"
    folder.mkdir(exist_ok=True)
    real = shm.segment_path(Path(path))
    while time.perf_counter() < deadline:
        for kind in ("open", "truncated", "closed", "gone"):
            forged = folder / f"{kind}.pose"
            _forge(forged, kind)
            done.actions += 1
            try:
                with PoseReader(forged) as r:
                    r.latest()
            except PoseChannelError:
                done.refused += 1
        with PoseReader(real) as r:  # the genuine channel still reads
            r.latest()
        time.sleep(0.01)


def _forge(path: Path, kind: str) -> None:
    """A segment with a forged pose, made one hostile way."""
    from riftd.api import shm

    w = shm.PoseShmWriter(path)
    w.publish(99.0, (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1, shm.STATUS_CONNECTED)
    if kind == "closed":  # the flag set in the file, as a stopped daemon leaves it (close would unlink)
        with open(path, "r+b") as f:
            f.seek(shm.OFF_FLAGS)
            f.write(shm.FLAG_CLOSED.to_bytes(4, "little"))
    elif kind == "open":
        os.chmod(path, 0o666)
    elif kind == "truncated":
        os.truncate(path, shm.HEADER_SIZE)
    elif kind == "gone":
        with open(path, "r+b") as f:  # the pid of a process that has exited
            f.seek(24)
            f.write((2**22 + 1).to_bytes(4, "little"))  # above the default pid_max (2^22)


def _hostile_meshes(folder: Path) -> None:
    """The scenes the mesh attack sends, each naming one hostile model in ``folder``."""
    folder.mkdir()
    tri = {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}

    def model(name: str, uri: str = "m.bin", nodes: list[Any] | None = None, acc: Any = None) -> None:
        doc = {
            "asset": {"version": "2.0"},
            "buffers": [{"uri": uri, "byteLength": 36}],
            "bufferViews": [{"buffer": 0, "byteLength": 36}],
            "accessors": [acc or tri],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
            "nodes": nodes or [{"mesh": 0}],
            "scenes": [{"nodes": [0]}],
        }
        (folder / f"{name}.gltf").write_text(json.dumps(doc))
        (folder / f"{name}.toml").write_text(
            f'[materials.m]\ntype = "flat"\ncolor = [1, 1, 1]\n[[mesh]]\nfile = "{name}.gltf"\nmaterial = "m"\n'
        )

    (folder / "m.bin").write_bytes(bytes(36))
    os.mkfifo(folder / "fifo.bin")
    model("dev_zero", uri="/dev/zero")
    model("passwd", uri="../../../../etc/passwd")
    model("fifo", uri="fifo.bin")
    model("dag", nodes=[{"children": [i + 1, i + 1], "mesh": 0} for i in range(39)] + [{"mesh": 0}])
    model("chain", nodes=[{"children": [i + 1]} for i in range(99_999)] + [{"mesh": 0}])
    model("count", acc={**tri, "count": 3_000_000_000, "bufferView": None})


#: Each attack: (socket path, deadline, the scene FIFO, its tally, the connections it holds open).
_ATTACKERS: dict[str, Callable[[str, float, str, AttackResult, list[socket.socket]], None]] = {
    "amplify": _amplify,
    "pipeline": _pipeline,
    "churn": _churn,
    "garbage": _garbage,
    "flood": _flood,
    "scene": _scene,
    "mesh": _mesh,
    "spoof": _spoof,
}


def _attacker(kind: str, path: str, seconds: float, scene: str, q: Queue[Result]) -> None:
    """One attack for ``seconds``; reports what it got done (sent, connections, refusals)."""
    deadline = time.perf_counter() + seconds
    done = AttackResult(kind)
    held: list[socket.socket] = []
    _ATTACKERS[kind](path, deadline, scene, done, held)
    time.sleep(max(0.0, deadline - time.perf_counter()))  # hold what it has until the phase ends
    for s in held:
        s.close()
    q.put(done)


# ----------------------------------------------------------------------------- daemon side


def _peak_rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _phase(path: str, seconds: float, hz: float, attacks: list[str], scene: str) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    q: Queue[Result] = ctx.Queue()
    ready = ctx.Event()
    procs = [ctx.Process(target=_good_client, args=(path, seconds, hz, q, ready))]
    procs[0].start()
    ready.wait(30)
    # The churn starts last: it exhausts the uid's connection rate, which would otherwise keep the
    # other attackers from connecting at all (and hide the defences they exercise).
    for a in sorted(attacks, key=lambda a: a == "churn"):
        if a == "churn":
            time.sleep(min(1.0, seconds / 4))
        p = ctx.Process(target=_attacker, args=(a, path, seconds, scene, q))
        p.start()
        procs.append(p)
    results = [q.get(timeout=seconds + 120) for _ in procs]
    for p in procs:
        p.join(30)
    good = next(r for r in results if isinstance(r, GoodResult))
    hist = Histogram()
    hist.merge(good.bins)
    return {
        "pose_ms": {
            "p50": hist.percentile(50) * 1e3,
            "p99": hist.percentile(99) * 1e3,
            "max": good.max_s * 1e3,
        },
        "pose_requests": good.n,
        "pose_errors": good.errors,
        "attackers": [
            {"attack": r.attack, "actions": r.actions, "refused": r.refused}
            for r in results
            if isinstance(r, AttackResult)
        ],
    }


@dataclass(frozen=True)
class _Run:
    """The rounds and what the daemon counted over them."""

    rounds: list[dict[str, Any]]
    lost: int
    samples: int
    frames: int
    faults: dict[str, int]


def _rounds(args: ChaosArgs) -> _Run:
    """The daemon, then ``rounds`` x (a quiet phase, an attacked phase)."""
    rounds: list[dict[str, Any]] = []
    with bench_daemon(render=args.render, snapshots=True, prefix="riftd-chaos-") as d:
        pipeline, server = d.pipeline, d.server
        assert server is not None
        fifo = d.workdir / "scene.toml"
        os.mkfifo(fifo)
        _hostile_meshes(d.workdir / "hostile")
        from riftd.api import shm

        channel = shm.PoseShmWriter(shm.segment_path(d.socket))  # the genuine channel beside the forgeries
        pipeline.add_observer(channel)
        sock = str(d.socket)
        lost0 = pipeline.continuity()["lost_in_pipeline"]
        samples0 = pipeline.samples_fed
        for k in range(args.rounds):
            quiet = _phase(sock, args.seconds, args.pose_hz, [], "")
            attacked = _phase(sock, args.seconds, args.pose_hz, args.attacks, str(fifo))
            rounds.append({"quiet": quiet, "attack": attacked})
            print(
                f"  round {k + 1}: pose p99 quiet {quiet['pose_ms']['p99']:.2f} ms, under attack "
                f"{attacked['pose_ms']['p99']:.2f} ms; errors {attacked['pose_errors']}",
                file=sys.stderr,
            )
        channel.close()
        return _Run(
            rounds=rounds,
            lost=pipeline.continuity()["lost_in_pipeline"] - lost0,
            samples=pipeline.samples_fed - samples0,
            frames=pipeline.frames,
            faults=dict(server.faults.counts),
        )


def run(ns: argparse.Namespace) -> int:
    from riftd.core import paths

    args = ChaosArgs.read(ns)
    print(
        f"bench chaos: replaying the demo capture in a loop, rendering {'on' if args.render else 'off'}; "
        f"{args.rounds} rounds of {args.seconds:g} s quiet + {args.seconds:g} s under {', '.join(args.attacks)}",
        file=sys.stderr,
    )
    r = _rounds(args)
    report = _report(args, r)
    quiet99, attack99 = report["pose_p99_ms"]["quiet"]["median"], report["pose_p99_ms"]["attack"]["median"]
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    try:
        paths.write_atomic(out / "results.json", json.dumps(report, indent=2).encode() + b"\n")
    except OSError as exc:
        print(f"bench chaos: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"lost samples {r.lost} of {r.samples}; peak RSS {report['peak_rss_mib']:.0f} MiB (this process: "
            f"pipeline, server, harness)\n"
            f"good client pose p99: quiet {quiet99:.2f} ms, under attack {attack99:.2f} ms "
            f"(x{report['p99_ratio']:.2f}; medians of {args.rounds} rounds), "
            f"errors under attack {report['pose_errors_under_attack']}\n"
            f"server refused/counted: {r.faults}\nresults: {out / 'results.json'}"
        )
    return 0 if r.lost == 0 else 1


def _report(args: ChaosArgs, r: _Run) -> dict[str, Any]:
    def med(phase: str, key: str) -> dict[str, float]:
        vals = [rd[phase]["pose_ms"][key] for rd in r.rounds]
        return {"median": statistics.median(vals), "min": min(vals), "max": max(vals)}

    report: dict[str, Any] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_average_1m": os.getloadavg()[0],
        "rendering": args.render,
        "rounds": args.rounds,
        "phase_seconds": args.seconds,
        "attacks": args.attacks,
        "lost_samples": r.lost,
        "samples": r.samples,
        "frames": r.frames,
        "peak_rss_mib": _peak_rss_mib(),
        "pose_p99_ms": {"quiet": med("quiet", "p99"), "attack": med("attack", "p99")},
        "pose_p50_ms": {"quiet": med("quiet", "p50"), "attack": med("attack", "p50")},
        "pose_errors_under_attack": sum(rd["attack"]["pose_errors"] for rd in r.rounds),
        "server_faults": r.faults,
        "per_round": r.rounds,
    }
    quiet99, attack99 = report["pose_p99_ms"]["quiet"]["median"], report["pose_p99_ms"]["attack"]["median"]
    report["p99_ratio"] = attack99 / quiet99 if quiet99 > 0 else float("nan")
    return report
