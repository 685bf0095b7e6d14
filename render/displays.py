"""Which display to present on: the monitors glfw sees, the DK2 among them (by name or by its EDID),
``--display NAME`` matching, and the probe ``riftd doctor`` reports.

The DK2 in extended mode is a monitor beside the desktop: a portrait 1080 x 1920 OLED at 75 Hz.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from riftd.core.contracts import JsonObject

try:
    import glfw
except ImportError as exc:  # its import loads libglfw: refused where it cannot (require_glfw says so)
    _GLFW_MISSING: ImportError | None = exc
else:
    _GLFW_MISSING = None

if TYPE_CHECKING:
    # glfw's stubs name its pointer types only there (the package itself has no such attribute).
    from glfw import _GLFWmonitorPointerT as Monitor

#: The panel's native mode and refresh (LibOVR 0.4.4's DK2 profile; dk2.toml [panel]).
DK2_NATIVE_SIZE = (1080, 1920)
DK2_REFRESH_HZ = 75.0
#: Case-insensitive patterns for a glfw monitor name. Windows and macOS give the EDID product name
#: ("Rift DK2"); Wayland compositors give a description holding the EDID make ("Oculus VR ...", "OVR ...").
#: On X11, glfw names monitors by RandR output ("HDMI-1"), so the EDID in /sys/class/drm decides there.
DK2_NAME_PATTERN = re.compile(r"rift|oculus|\bovr", re.IGNORECASE)
#: EDID: PNP manufacturer id of Oculus VR and the DK2's monitor-name descriptor.
DK2_EDID_VENDOR = "OVR"
DK2_EDID_NAME = re.compile(r"rift", re.IGNORECASE)


class DisplayError(RuntimeError):
    """The requested display cannot be used (no display server, no such monitor, no GL 4.3): says why."""


def require_glfw() -> None:
    """DisplayError when the glfw package (or the libglfw it loads) could not be imported."""
    if _GLFW_MISSING is not None:
        raise DisplayError(f"the presenter needs the glfw package ({_GLFW_MISSING})") from _GLFW_MISSING


@dataclass(frozen=True)
class MonitorInfo:
    name: str
    width: int  # current video mode, pixels
    height: int
    refresh_hz: float  # 0 when the server does not say (Xvfb)
    handle: Monitor | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class EdidInfo:
    connector: str  # DRM connector, e.g. "HDMI-A-1" (from /sys/class/drm/card0-HDMI-A-1)
    vendor: str  # 3-letter PNP id
    name: str  # monitor-name descriptor, "" if none


def parse_edid(data: bytes) -> tuple[str, str] | None:
    """(PNP vendor id, monitor name) from an EDID base block, or None if it is not one."""
    if len(data) < 128 or data[:8] != b"\x00\xff\xff\xff\xff\xff\xff\x00":
        return None
    v = (data[8] << 8) | data[9]
    vendor = "".join(chr(((v >> s) & 0x1F) + 64) for s in (10, 5, 0))
    name = ""
    for off in (54, 72, 90, 108):
        d = data[off : off + 18]
        if d[0] == 0 and d[1] == 0 and d[3] == 0xFC:  # display descriptor: monitor name
            name = d[5:18].split(b"\n")[0].decode("ascii", "replace").strip()
    return vendor, name


def read_drm_edids(root: str | Path = "/sys/class/drm") -> list[EdidInfo]:
    """Connected monitors' EDIDs from the kernel (Linux); empty where there is no /sys/class/drm."""
    out: list[EdidInfo] = []
    for path in sorted(Path(root).glob("card*-*/edid")):
        try:
            parsed = parse_edid(path.read_bytes())
        except OSError:
            continue
        if parsed:
            connector = path.parent.name.split("-", 1)[1]
            out.append(EdidInfo(connector, *parsed))
    return out


def _connector_key(name: str) -> tuple[str, int] | None:
    """("HDMI", 1) from "HDMI-A-1", "HDMI-1", "HDMI1"; ("DP", 2) from "DisplayPort-2" / "DP-2"."""
    m = re.match(r"([A-Za-z]+)(?:-[A-Z])?-?(\d+)$", name.strip())
    if not m:
        return None
    kind = m.group(1).upper()
    kind = {"DISPLAYPORT": "DP", "HDMIA": "HDMI"}.get(kind, kind)
    return kind, int(m.group(2))


def _is_dk2_mode(m: MonitorInfo) -> bool:
    return (m.width, m.height) in (DK2_NATIVE_SIZE, DK2_NATIVE_SIZE[::-1]) and (
        m.refresh_hz == 0 or abs(m.refresh_hz - DK2_REFRESH_HZ) < 1.5
    )


def find_dk2_monitor(
    monitors: Sequence[MonitorInfo], edids: Iterable[EdidInfo] = ()
) -> tuple[MonitorInfo | None, str]:
    """The DK2's monitor and the rule that found it (for the log), or (None, why not).

    In order: a glfw monitor name matching ``DK2_NAME_PATTERN``; an EDID with vendor "OVR" or a "Rift"
    name whose connector matches a monitor's name; with such an EDID present, the one monitor in the DK2's
    mode (1080 x 1920 or 1920 x 1080 at 75 Hz). A 75 Hz portrait monitor alone is not taken for a DK2.
    """
    named = [m for m in monitors if DK2_NAME_PATTERN.search(m.name)]
    if len(named) >= 1:
        return named[0], f"monitor name {named[0].name!r} matches {DK2_NAME_PATTERN.pattern!r}"
    rifts = [e for e in edids if e.vendor == DK2_EDID_VENDOR or DK2_EDID_NAME.search(e.name)]
    if not rifts:
        names = ", ".join(repr(m.name) for m in monitors) or "none"
        return None, f"no DK2 among the monitors ({names}) and no Oculus EDID connected"
    for e in rifts:
        key = _connector_key(e.connector)
        for m in monitors:
            if key is not None and _connector_key(m.name) == key:
                return m, f"EDID {e.vendor} {e.name!r} on connector {e.connector} = monitor {m.name!r}"
    sized = [m for m in monitors if _is_dk2_mode(m)]
    if len(sized) == 1:
        return (
            sized[0],
            f"EDID {rifts[0].vendor} {rifts[0].name!r} connected; {sized[0].name!r} is the only monitor in the DK2's mode",
        )
    return None, (
        f"an Oculus EDID is connected ({rifts[0].connector}) but no monitor could be matched to it "
        f"({len(sized)} in the DK2's mode); is the DK2 in extended mode and enabled? name it with --display NAME"
    )


def pick_monitor(spec: str, monitors: Sequence[MonitorInfo]) -> MonitorInfo:
    """``--display NAME``: exact name (case-insensitive), else a unique substring; DisplayError otherwise."""
    names = ", ".join(repr(m.name) for m in monitors) or "none"
    exact = [m for m in monitors if m.name.lower() == spec.lower()]
    if exact:
        return exact[0]
    part = [m for m in monitors if spec.lower() in m.name.lower()]
    if len(part) == 1:
        return part[0]
    if part:
        raise DisplayError(f"--display {spec!r} matches several monitors: {', '.join(m.name for m in part)}")
    raise DisplayError(f"--display {spec!r}: no such monitor (monitors: {names})")


def display_server_available(env: Mapping[str, str] | None = None) -> bool:
    env = os.environ if env is None else env
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def list_monitors() -> list[MonitorInfo]:
    """glfw's monitors with their current modes (glfw must be initialised)."""
    require_glfw()
    out: list[MonitorInfo] = []
    for h in glfw.get_monitors() or []:
        mode = glfw.get_video_mode(h)
        raw: str | bytes = glfw.get_monitor_name(h)
        name = raw.decode("utf-8", "replace") if isinstance(raw, bytes) else str(raw)
        out.append(MonitorInfo(name, mode.size.width, mode.size.height, float(mode.refresh_rate), h))
    return out


def probe_displays(
    env: Mapping[str, str] | None = None, edids: Iterable[EdidInfo] | None = None
) -> JsonObject:
    """What ``--display auto`` would find, for ``riftd doctor``: the display server, the monitors and
    their modes, the Oculus EDIDs, and the DK2's monitor with the rule that found it (or why none)."""
    edids = list(read_drm_edids() if edids is None else edids)
    server = display_server_available(env)
    out: JsonObject = {
        "display_server": server,
        "monitors": [],
        "oculus_edids": [
            e.__dict__ for e in edids if e.vendor == DK2_EDID_VENDOR or DK2_EDID_NAME.search(e.name)
        ],
        "dk2_monitor": None,
        "why": "",
    }
    if not server:
        out["why"] = "no display server ($DISPLAY / $WAYLAND_DISPLAY unset): riftd runs headless"
        return out
    require_glfw()
    if not glfw.init():
        out["why"] = "glfw could not connect to the display server"
        return out
    try:
        monitors = list_monitors()
        out["monitors"] = [
            {"name": m.name, "width": m.width, "height": m.height, "refresh_hz": m.refresh_hz}
            for m in monitors
        ]
        monitor, why = find_dk2_monitor(monitors, edids)
        out["dk2_monitor"] = monitor.name if monitor else None
        out["why"] = why
    finally:
        glfw.terminate()
    return out
