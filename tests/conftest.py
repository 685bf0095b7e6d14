"""Shared fixtures: paths to the shared references and one headless GL context per session."""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.drivers import register_scheme
from riftd.drivers.registry import SourceFactory, SourceSpec, unregister_scheme

from riftd.core.device_info import DeviceInfo
from riftd.core.sensor import (
    REPORT_DTYPE,
    SAMPLE_DTYPE,
    EndOfStream,
    LinkState,
    SampleBatch,
    SensorSource,
    SourceCapabilities,
    StreamStats,
)

if TYPE_CHECKING:  # the fixtures import GL and the simulators when first used, not at collection
    import moderngl
    from riftd.render.optics import Hmd

    from riftd.sim.grbl import GrblSim

#: Fixtures shared across folders: the Xvfb display for window tests, the daemon's test doubles.
pytest_plugins = ("tests.support.xvfb", "tests.support.daemon", "tests.support.wallclock")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
BROAD = Path(os.environ.get("RIFTD_BROAD_DIR") or SHARED / "data" / "broad")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def broad_dir() -> Path:
    if not (BROAD / "07_undisturbed_fast_rotation_B.hdf5").exists():
        pytest.skip(f"BROAD trials not found at {BROAD}")
    return BROAD


@pytest.fixture(scope="session")
def hmd() -> Hmd:
    """The bundled DK2 description (configs/hmd/dk2.toml). Hmd is frozen: tests vary it with ``replace``."""
    from riftd.render.optics import Hmd

    return Hmd.load()


@pytest.fixture(scope="session")
def gl_ctx() -> Iterator[moderngl.Context]:
    """A standalone EGL context. Fails (does not skip) with the package hint when EGL is missing."""
    from riftd.render.context import create_context

    ctx = create_context()
    yield ctx
    ctx.release()


# Small scenes shared by the render and presentation tests. Unlit (flat materials): those tests are
# about sampling, accounting and presentation, not shading. Line numbers matter to error-message tests.
CHEAP_SCENE = """
[materials.floor]
type = "flat"
color = [0.6, 0.6, 0.6]
checker_color = [0.2, 0.2, 0.2]
checker_scale = 0.5
[materials.ball]
type = "flat"
color = [0.8, 0.2, 0.1]
[[planes]]
normal = [0.0, 1.0, 0.0]
material = "floor"
[[spheres]]
center = [0.0, 1.2, -3.0]
radius = 1.0
material = "ball"
"""

FLAT_SCENE = """
[materials.m]
type = "flat"
color = [0.5, 0.5, 0.5]
[[spheres]]
center = [0.0, 1.6, -3.0]
radius = 1.0
material = "m"
"""


# The least scene whose secondary-ray counts depend on the pose: a mirror sphere (reflection rays where
# it covers the view) and a shadowing light (shadow rays where a surface faces it). The bundled gallery
# has the same features at several times the cost per frame on llvmpipe.
MIRROR_SCENE = """
name = "mirror"
description = "a mirror sphere and a Lambert sphere on a checker floor, one shadowing light"
viewer = [0.0, 1.6, 0.0]
ambient = 0.08
max_bounces = 1
[background]
zenith = [0.20, 0.35, 0.75]
horizon = [0.85, 0.88, 0.92]
ground = [0.35, 0.32, 0.28]
[materials.floor]
type = "lambert"
color = [0.85, 0.85, 0.85]
checker_color = [0.15, 0.15, 0.18]
checker_scale = 0.5
[materials.mirror]
type = "phong"
color = [0.9, 0.9, 0.95]
specular = 0.8
shininess = 200.0
mirror = 0.9
[[planes]]
normal = [0.0, 1.0, 0.0]
offset = 0.0
material = "floor"
[[spheres]]
center = [0.3, 1.2, -2.5]
radius = 0.8
material = "mirror"
[[spheres]]
center = [-1.6, 0.6, -2.6]
radius = 0.6
material = "floor"
[[lights]]
type = "directional"
direction = [-0.3, -1.0, -0.5]
color = [1.0, 0.95, 0.85]
intensity = 0.9
shadows = true
"""


@pytest.fixture(scope="session")
def mirror_scene_toml() -> str:
    """A mirror sphere and a shadowing light: secondary-ray counts that depend on the pose."""
    return MIRROR_SCENE


@pytest.fixture(scope="session")
def cheap_scene_toml() -> str:
    """A checkered floor and a ball: edges and texture to compare, cheap to trace."""
    return CHEAP_SCENE


@pytest.fixture(scope="session")
def flat_scene_toml() -> str:
    """One grey sphere (its radius on line 7): the smallest scene that renders something."""
    return FLAT_SCENE


# --- A toy ``sine:`` sensor source, registered through the public scheme registry as a plugin would
# be. Head upright (gravity along head +Y), gyro about +Y: omega(t) = A sin(2 pi f t), so the yaw is
# theta(t) = A / (2 pi f) (1 - cos(2 pi f t)), the truth command and output tests hold traces to.

RATE_HZ = 1000.0
T_HOST0 = 500.0  # host time of the first sample, on the source's virtual clock


def sine_yaw_deg(t: NDArray[np.float64], amp_dps: float, freq_hz: float) -> NDArray[np.float64]:
    """The yaw (degrees) the sine source has turned by at device time ``t``."""
    w = 2 * math.pi * freq_hz
    return (1.0 - np.cos(w * np.asarray(t))) * (amp_dps / w)


class SineSource(SensorSource):
    """``seconds`` of 1 kHz samples, ``chunk`` per read at most. At speed 0 the clock jumps to each
    batch (as fast as read is called); at speed s > 0 samples are due at s times wall time."""

    kind = "sine"
    capabilities = SourceCapabilities(virtual_clock=True, finite=True)

    def __init__(
        self,
        seconds: float = 2.0,
        amp_dps: float = 90.0,
        freq_hz: float = 0.5,
        chunk: int = 40,
        speed: float = 0.0,
    ) -> None:
        n = round(seconds * RATE_HZ)
        s = np.zeros(n, SAMPLE_DTYPE)
        s["t_device_s"] = np.arange(n) / RATE_HZ
        s["t_host_s"] = T_HOST0 + s["t_device_s"] + 0.002
        s["sample_count"] = np.arange(n)
        # The gyro reads the rate at the middle of the step to the next sample: integrating sample by
        # sample then follows the analytic yaw to second order.
        s["gyro"][:, 1] = np.radians(amp_dps) * np.sin(
            2 * math.pi * freq_hz * (s["t_device_s"] + 0.5 / RATE_HZ)
        )
        s["accel"][:, 1] = 9.80665
        s["mag"][:, 2] = -0.4
        s["temperature_c"] = 30.0
        self.samples, self.chunk, self.speed = s, chunk, speed
        self._wall0: float | None = None
        self._blocked = threading.Event()  # never set: what a read blocks on while no sample is due
        self.amp_dps, self.freq_hz = amp_dps, freq_hz
        self._i = 0
        self._state = LinkState.DISCONNECTED
        self._stats = StreamStats()

    def open(self) -> None:
        self._state = LinkState.CONNECTED
        self._wall0 = time.monotonic()

    def read(self, timeout_s: float = 0.1) -> SampleBatch | None:
        if self._i >= len(self.samples):
            self._state = LinkState.ENDED
            raise EndOfStream("sine")
        end = self._i + self.chunk
        if self.speed > 0:
            due = int(np.searchsorted(self.samples["t_host_s"], self.clock(), side="right"))
            if due <= self._i:
                # a device read blocks until a report is due (or its timeout passes)
                self._blocked.wait(min(timeout_s, 0.005))
                return None
            end = min(end, due)
        s = self.samples[self._i : end]
        self._i += len(s)
        self._stats.samples += len(s)
        self._stats.reports += len(s)
        r = np.zeros(len(s), REPORT_DTYPE)
        r["t_host_s"], r["t_device_s"], r["sample_count"], r["num_samples"] = (
            s["t_host_s"],
            s["t_device_s"],
            s["sample_count"],
            1,
        )
        return SampleBatch(s, r)

    def close(self) -> None:
        if self._state != LinkState.ENDED:
            self._state = LinkState.DISCONNECTED

    @property
    def state(self) -> LinkState:
        return self._state

    @property
    def stats(self) -> StreamStats:
        return self._stats

    @property
    def device(self) -> DeviceInfo:
        return DeviceInfo(vendor_id=0, product_id=0, product="sine test source")

    def clock(self) -> float:
        if self.speed > 0 and self._wall0 is not None:
            return T_HOST0 + (time.monotonic() - self._wall0) * self.speed
        return float(self.samples["t_host_s"][max(0, self._i - 1)])


def _spec_float(spec: SourceSpec, name: str, default: float) -> float:
    value = spec.get_float(name, default)
    return default if value is None else value


def open_sine(spec: SourceSpec, /, **opts: object) -> SineSource:
    """``sine:?seconds=2&amp=90&freq=0.5&speed=1``; the ``speed`` option (``riftd replay --speed``)
    overrides the spec's."""
    spec.check_params(("seconds", "amp", "freq", "speed"))
    speed = opts.pop("speed", _spec_float(spec, "speed", 1.0))
    if not isinstance(speed, int | float):
        raise TypeError(f"sine: the speed option is {speed!r}, not a number")
    if opts:
        raise TypeError(f"sine: takes no option {', '.join(sorted(opts))}")
    return SineSource(
        seconds=_spec_float(spec, "seconds", 2.0),
        amp_dps=_spec_float(spec, "amp", 90.0),
        freq_hz=_spec_float(spec, "freq", 0.5),
        speed=speed,
    )


#: ``sine_truth(t, amp_dps, freq_hz)``: the yaw (degrees) the sine source has turned by at times ``t``.
SineTruth = Callable[[NDArray[np.float64], float, float], NDArray[np.float64]]


@pytest.fixture
def sine_truth() -> SineTruth:
    """``sine_yaw_deg(t, amp_dps, freq_hz)``: the yaw the sine source has turned by."""
    return sine_yaw_deg


@pytest.fixture
def sine_scheme() -> Iterator[SourceFactory]:
    register_scheme("sine", open_sine)
    yield open_sine
    unregister_scheme("sine")


@pytest.fixture
def isolated_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """No user config or state leaks into an in-process command run."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    (tmp_path / "run").mkdir()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    return tmp_path


@pytest.fixture(autouse=True)
def _riftd_logging_propagates() -> Iterator[None]:
    """`riftd.cli.main.main` run in-process (its setup_logging) makes the "riftd" logger stop propagating,
    which would hide later tests' log records from caplog: every test ends with the default."""
    yield
    logger = logging.getLogger("riftd")
    logger.handlers[:], logger.level, logger.propagate = [], logging.NOTSET, True


class GrblFactory(Protocol):
    """``grbl_sim(settings=None, start_in_alarm=False)``: a started GrblSim (its constructor's options)."""

    def __call__(self, settings: dict[int, float] | None = None, start_in_alarm: bool = False) -> GrblSim: ...


@pytest.fixture
def grbl_sim() -> Iterator[GrblFactory]:
    """Simulated Grbl 1.1 rigs on ptys: ``grbl_sim(**options)`` starts one; all are closed after the test."""
    from riftd.sim.grbl import GrblSim

    sims: list[GrblSim] = []

    def make(settings: dict[int, float] | None = None, start_in_alarm: bool = False) -> GrblSim:
        sim = GrblSim(settings, start_in_alarm).start()
        sims.append(sim)
        return sim

    yield make
    for s in sims:
        s.close()


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """The tests that ran against the wall clock, apart from the rest: their outcome can depend on the
    machine's load (they assert on counts and orderings, never durations), so a failure there reads
    differently from one in a test that runs on injected clocks."""
    rows = []
    for outcome in ("passed", "failed", "error", "skipped"):
        for rep in terminalreporter.stats.get(outcome, []):
            if getattr(rep, "when", "call") in ("call", "setup") and "realtime" in getattr(
                rep, "keywords", {}
            ):
                rows.append((outcome, rep.nodeid, round(getattr(rep, "duration", 0.0), 1)))
    if not rows:
        return
    counts = {o: sum(1 for r in rows if r[0] == o) for o in ("passed", "failed", "error", "skipped")}
    terminalreporter.section("real-time tests (marked realtime)")
    terminalreporter.line(", ".join(f"{n} {o}" for o, n in counts.items() if n))
    for outcome, nodeid, seconds in rows:
        if outcome != "passed":
            terminalreporter.line(f"{outcome.upper()} {nodeid} ({seconds} s)")
