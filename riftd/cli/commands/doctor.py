"""`riftd doctor`: is this machine ready for a live DK2? Lists Oculus devices (hidapi and pyusb),
checks device-node permissions, the udev rule and an EGL OpenGL context, shows the displays frames
could be presented on (``--display auto``), and says what to fix.

Exit codes: 0 ready (headset usable, GL works); 1 something to fix (permissions, GL, USB library);
3 no headset connected (nothing else wrong: replaying captures works). The display section informs
only: without a display server riftd runs headless, which is not a fault.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

from riftd.cli.args import Subparsers
from riftd.core.contracts import JsonObject

if TYPE_CHECKING:
    from riftd.drivers.discovery import UsbDevice
    from riftd.drivers.dk2.discovery import HidCandidate

READY, FIX, NO_HEADSET = 0, 1, 3
RULE_DIRS = ("/etc/udev/rules.d", "/run/udev/rules.d", "/usr/lib/udev/rules.d", "/lib/udev/rules.d")


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "doctor",
        help="check the headset, permissions and OpenGL; say what to fix",
        description="Check what riftd needs for a live DK2: the headset's USB devices (HMD 2833:0021, "
        "hub 2833:2021, camera 2833:0201), permission on their /dev nodes, the udev rule, and a "
        "headless EGL OpenGL context; shows the display server and monitors (where the DK2's panel is).",
        epilog="exit status: 0 ready, 1 something to fix, 3 no headset connected (replay still works)",
    )
    p.add_argument("--json", action="store_true", help="machine-readable report")
    p.add_argument(
        "--source",
        metavar="SPEC",
        default="dk2:",
        help="the source `riftd run --source` would use (default dk2:); checked without opening it",
    )
    p.set_defaults(func=run)


def udev_rule_files() -> list[str]:
    """Installed udev rule files that mention the Oculus vendor id."""
    hits: list[str] = []
    for d in RULE_DIRS:
        for f in sorted(glob.glob(f"{d}/*.rules")):
            try:
                with open(f, encoding="utf-8", errors="replace") as fh:
                    if "2833" in fh.read():
                        hits.append(f)
            except OSError:
                continue
    return hits


def check_gl() -> JsonObject:
    try:
        from riftd.render.context import GLUnavailable, create_context, describe
    except ImportError as exc:
        return {"ok": False, "problem": f"cannot import the renderer: {exc}"}
    try:
        ctx = create_context()
    except GLUnavailable as exc:
        return {"ok": False, "problem": str(exc)}
    try:
        return {"ok": True, **describe(ctx)}
    finally:
        ctx.release()


def check_displays() -> JsonObject:
    """``riftd.render.displays.probe_displays()``; a probe that fails is reported, not raised."""
    try:
        from riftd.render.displays import probe_displays

        return probe_displays()
    except Exception as exc:  # glfw missing or the display server refusing: report, don't crash
        return {
            "display_server": None,
            "monitors": [],
            "oculus_edids": [],
            "dk2_monitor": None,
            "why": f"display probe failed: {exc}",
        }


def check_source(spec: str, headsets: list[HidCandidate]) -> tuple[JsonObject, str | None]:
    """What ``spec`` names (built through open_source, never opened) and, for a DK2 picked by serial
    or path, whether that headset is among ``headsets``; the second value is a fix, if one is needed."""
    from riftd.core.sensor import SensorError
    from riftd.drivers import open_source
    from riftd.drivers.registry import parse_spec

    try:
        parsed = parse_spec(spec)
        src = open_source(spec)
    except SensorError as exc:
        return {"spec": spec, "ok": False, "problem": str(exc)}, str(exc)
    info: JsonObject = {
        "spec": spec,
        "ok": True,
        "kind": src.kind,
        "capabilities": asdict(src.capabilities),
    }
    if parsed.scheme == "dk2" and headsets:
        serial, path = parsed.params.get("serial"), parsed.params.get("path")
        found = [
            h
            for h in headsets
            if (serial is None or h.serial == serial) and (path is None or path in (h.node, h.path.decode()))
        ]
        if not found:
            info.update(ok=False, problem=f"no attached DK2 matches {spec}")
            serials = ", ".join(repr(h.serial) for h in headsets)
            return info, f"no attached DK2 matches --source {spec} (attached: {serials})"
    return info, None


def check_priority() -> JsonObject:
    """CPU priorities the daemon applies with the bundled config (riftd/daemon/priority.py)."""
    from riftd.core import paths
    from riftd.daemon.config import Config
    from riftd.daemon.priority import probe

    c = Config.load(paths.config_file("riftd.toml"))
    return probe(c["render.nice"], c["render.sched"], c["render.lp_threads"])


@dataclass(frozen=True)
class HidEntry:
    """One HID interface hidapi listed, and the permission problem on its node (None: none)."""

    candidate: HidCandidate
    problem: str | None

    def to_json(self) -> JsonObject:
        c = self.candidate
        return asdict(c) | {"path": c.path.decode(errors="replace"), "problem": self.problem}


@dataclass
class DoctorReport:
    """Everything doctor knows; ``fixes`` lists what to do, ``status`` is the exit code."""

    hid: list[HidEntry] = field(default_factory=list)
    usb: list[UsbDevice] = field(default_factory=list)
    fixes: list[str] = field(default_factory=list)
    hid_error: str | None = None
    usb_error: str | None = None
    udev_rules: list[str] = field(default_factory=list)
    udev_note: str | None = None
    #: what is not a fault now but will be one (no udev rule while no headset is connected)
    notes: list[str] = field(default_factory=list)
    source: JsonObject = field(default_factory=dict)
    gl: JsonObject = field(default_factory=dict)
    displays: JsonObject = field(default_factory=dict)
    priority: JsonObject = field(default_factory=dict)
    headset: bool = False
    status: int = NO_HEADSET

    def to_json(self) -> JsonObject:
        """``--json``: the keys in this order; the error and note keys only when there is one."""
        out: JsonObject = {"hid": [h.to_json() for h in self.hid], "usb": [asdict(u) for u in self.usb]}
        out["fixes"] = self.fixes
        for key in ("hid_error", "usb_error"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        out["udev_rules"] = self.udev_rules
        if self.udev_note is not None:
            out["udev_note"] = self.udev_note
        out["notes"] = self.notes
        out.update(
            source=self.source,
            gl=self.gl,
            displays=self.displays,
            priority=self.priority,
            headset=self.headset,
            status=self.status,
        )
        return out


def collect(
    hid_module: Any = None,
    usb_lister: Callable[[], list[UsbDevice]] | None = None,
    gl_check: Callable[[], JsonObject] = check_gl,
    display_check: Callable[[], JsonObject] = check_displays,
    source: str = "dk2:",
    priority_check: Callable[[], JsonObject] = check_priority,
) -> DoctorReport:
    """Everything doctor knows. ``hid_module``: a hidapi module (tests pass riftd.sim.dk2's fake)."""
    from riftd.drivers import discovery
    from riftd.drivers.dk2 import discovery as dk2_discovery
    from riftd.drivers.pyusb import UsbUnavailable

    r = DoctorReport()
    fixes = r.fixes
    cands: list[HidCandidate] = []
    try:
        cands = dk2_discovery.enumerate_hid(hid_module)
        r.hid = [HidEntry(c, discovery.node_problem(c.node)) for c in cands]
    except Exception as exc:  # hidapi missing or its library failing: report, don't crash
        r.hid_error = f"hidapi unavailable: {exc}"
        fixes.append("install hidapi: pip install hidapi")
    try:
        r.usb = (usb_lister or dk2_discovery.list_oculus_usb_devices)()
    except UsbUnavailable as exc:
        r.usb_error = str(exc)
        fixes.append(str(exc))
    headsets = [c for c in cands if c.accepted]
    perm = [h.problem for h in r.hid if h.candidate.accepted and h.problem]
    perm += [u.problem for u in r.usb if u.problem]
    for problem in perm:
        fixes.append(f"{problem}: {discovery.permission_fix()}")
    r.udev_rules = udev_rule_files()
    if (headsets or r.usb) and not r.udev_rules and not perm:
        r.udev_note = "no udev rule for 2833 is installed, but the nodes are accessible (running as root?)"
    elif (headsets or r.usb) and not r.udev_rules:
        fixes.append(f"no udev rule for the Oculus vendor id 2833 is installed: {discovery.permission_fix()}")
    elif not r.udev_rules and sys.platform.startswith("linux"):
        r.notes.append(
            "no udev rule for the Oculus vendor id 2833 is installed: a headset plugged in now would be "
            f"root-only; {discovery.permission_fix()}"
        )
    hmd_usb = [u for u in r.usb if u.product_id == dk2_discovery.DK2_PID]
    if hmd_usb and not headsets and not r.hid_error:
        fixes.append(
            "the DK2 is on USB but no accepted HID interface was found (see the HID list); "
            "check that the usbhid driver is bound (dmesg)"
        )
    r.source, fix = check_source(source, headsets)
    if fix:
        fixes.append(fix)
    r.gl = gl_check()
    if not r.gl["ok"]:
        fixes.append(str(r.gl["problem"]))
    r.displays = display_check()
    r.priority = priority_check()
    r.headset = bool(headsets)
    r.status = FIX if fixes else (READY if headsets else NO_HEADSET)
    return r


def print_report(r: DoctorReport) -> None:
    print("riftd doctor")
    if r.hid_error:
        print(f"  HID      {r.hid_error}")
    for h in r.hid:
        c = h.candidate
        mark = "ok " if c.accepted and not h.problem else "-- " if not c.accepted else "!! "
        print(
            f"  HID  {mark} {c.node or c.path.decode(errors='replace')}  {c.vendor_id:04x}:{c.product_id:04x} "
            f"{c.manufacturer or '?'} {c.product or ''} serial {c.serial or '?'}: {h.problem or c.reason}"
        )
    if r.usb_error:
        print(f"  USB      {r.usb_error}")
    for u in r.usb:
        mark = "!! " if u.problem else "ok "
        print(
            f"  USB  {mark} bus {u.bus} device {u.address}  {u.vendor_id:04x}:{u.product_id:04x} "
            f"{u.name}  {u.problem or u.node}"
        )
    if not r.hid and not r.usb and not r.usb_error:
        print(
            "  No Oculus headset is connected (no USB device with vendor id 2833: no HMD 2833:0021, "
            "hub 2833:2021 or camera 2833:0201)."
        )
        print("  Plug in the DK2's USB cable and its power box, switch it on, then run `riftd doctor` again.")
        print("  Without a headset riftd still works on captures: `make demo`, `riftd dump`, `riftd replay`.")
    print(
        f"  udev     {', '.join(r.udev_rules) if r.udev_rules else 'no rule for 2833 installed'}"
        + (f" ({r.udev_note})" if r.udev_note else "")
    )
    _print_source(r.source)
    gl = r.gl
    print(
        "  OpenGL   "
        + (
            f"ok: {gl.get('GL_RENDERER')} / {gl.get('GL_VERSION')}"
            if gl["ok"]
            else f"not available: {gl['problem']}"
        )
    )
    print_displays(r.displays)
    if r.priority:
        p = r.priority
        print(
            f"  CPU      {p['cpus']} cores; render process nice +{p['render_nice']}, {p['render_sched']}, "
            f"LP_NUM_THREADS {p['lp_num_threads']}; reader and server threads {p['reader_thread']}"
            "; the frame and output threads the same way at real-time priority 1, under them"
        )
    if r.fixes:
        print("To fix:")
        for i, f in enumerate(r.fixes, 1):
            print(f"  {i}. {f}")
    elif r.headset:
        print("Ready: `riftd run` will use the headset.")
    elif r.notes:  # nothing is broken, but "nothing to fix" would contradict the lines above
        print("Captures work on this machine; before a headset is used live:")
        for i, note in enumerate(r.notes, 1):
            print(f"  {i}. {note}")
    else:
        print("Nothing to fix on this machine; connect a headset to use it live.")


def _print_source(src: JsonObject) -> None:
    if not src:
        return
    caps_obj = src.get("capabilities")
    caps = ", ".join(k for k, v in caps_obj.items() if v) if isinstance(caps_obj, dict) else ""
    print(
        f"  Source   {src['spec']}: "
        + (
            f"{src['kind']} ({caps or 'none'})"
            if src["ok"] and "kind" in src
            else str(src.get("problem", ""))
        )
    )


def _objects(value: object) -> list[Mapping[str, object]]:
    """The JSON objects in a list (anything else in it is skipped)."""
    return [v for v in value if isinstance(v, dict)] if isinstance(value, list) else []


def print_displays(d: JsonObject) -> None:
    """The display server, each monitor with its mode, Oculus EDIDs, and the DK2's monitor (or why none)."""
    if not d["display_server"]:
        print(f"  Display  {'unknown' if d['display_server'] is None else 'none'}: {d['why']}")
        return
    for m in _objects(d["monitors"]):
        mark = "DK2" if m["name"] == d["dk2_monitor"] else "   "
        hz = f"{m['refresh_hz']:g} Hz" if m["refresh_hz"] else "refresh rate not reported"
        print(f"  Display  {mark} {m['name']}  {m['width']}x{m['height']}, {hz}")
    for e in _objects(d["oculus_edids"]):
        print(f"  EDID     {e.get('connector', '?')}: {e.get('vendor', '?')} {e.get('name', '')}")
    found = f"DK2 monitor {d['dk2_monitor']}" if d["dk2_monitor"] else "no DK2 monitor"
    print(f"  Display  {found}" + (f": {d['why']}" if d["why"] else ""))


def run(ns: argparse.Namespace) -> int:
    source: str = ns.source
    as_json: bool = ns.json
    r = collect(source=source)
    if as_json:
        print(json.dumps(r.to_json(), indent=2, default=str))
    else:
        print_report(r)
    return r.status
