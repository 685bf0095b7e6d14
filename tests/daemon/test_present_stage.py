"""The presentation stage: presenter opened on the frame thread, renderer on its context, frame records
filled; with the latency stage beside it, latency from the fake headset's FrameID, ReadPixel restored
and the frame log written for --latency-report."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import moderngl
import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.drivers.dk2.codec import FEATURE_SIZES
from riftd.drivers.dk2.latency_tester import ReadPixelSwitch
from riftd.drivers.dk2.stream import SampleStream

from riftd.core.contracts import EyePositions, FrameRecord, Gaze, RenderResult, empty_rays
from riftd.core.sensor import LatencyTester, SourceCapabilities
from riftd.daemon.config import Config
from riftd.daemon.latency_stage import LatencyStage
from riftd.daemon.present import PresentStage
from riftd.latency import read_frame_log
from riftd.sim.latency_headset import FakeHeadset
from tests.support.xvfb import FreshThread

LIVE = SourceCapabilities(feature_reports=True, latency_tester=True, reconnects=True)


class _Source:
    """The fake headset's feature reports and clock, as a live SensorSource offers them."""

    capabilities = LIVE

    def __init__(self, headset: FakeHeadset) -> None:
        self.headset = headset

    def clock(self) -> float:
        return float(self.headset.host_clock())

    def get_feature(self, report_id: int) -> bytes:
        return bytes(self.headset.get_feature_report(report_id, FEATURE_SIZES[report_id]))

    def set_feature(self, data: bytes) -> None:
        self.headset.send_feature_report(bytes(data))

    def latency_tester(self) -> LatencyTester | None:
        return ReadPixelSwitch(self)


class _Renderer:
    """An in-process renderer whose output is a flat grey texture in the window's context."""

    def __init__(self, ctx: moderngl.Context | None) -> None:
        assert ctx is not None, "a window's context was expected"
        self.ctx = ctx
        self.output_texture = ctx.texture((1920, 1080), 4, np.full((1080, 1920, 4), 120, np.uint8).tobytes())
        self.closed = False

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,
    ) -> RenderResult:
        return RenderResult(empty_rays(), 0, 0.0, 0.0)

    def read_image(self) -> NDArray[np.uint8]:
        return np.zeros((1080, 1920, 3), np.uint8)

    def apply(self, config: Config) -> None:
        pass

    def close(self) -> None:
        self.output_texture.release()
        self.closed = True


@pytest.mark.realtime
def test_stage_presents_fills_records_and_measures_latency(
    x_env: str,
    fresh_thread: FreshThread,
    tmp_path: Path,
    config: Config,
) -> None:
    delay = 13e-3
    headset = FakeHeadset(delay_s=delay)
    headset.open_path(headset.path)
    before = headset.features[13]
    source = _Source(headset)
    stage = PresentStage("window", source, window_size=(216, 384))
    latency = LatencyStage(source, display=stage.display, frame_log=tmp_path / "run.frames.jsonl")
    stage.delivered_listeners.append(headset.delivered)  # the headset sees the pixel that went out
    latency.on_open()
    assert headset.read_pixel
    stream = SampleStream()
    newest: dict[str, float] = {}
    stop = threading.Event()

    def reader() -> None:
        while not stop.is_set():
            data = headset.read(64, 50)
            if data:
                batch = stream.feed(bytes(data), headset.host_clock())
                latency.on_batch(batch)
                if len(batch.samples):
                    newest["t"] = float(batch.samples["t_device_s"][-1])

    def frames() -> list[FrameRecord]:
        inner: list[_Renderer] = []

        def build(config: Config, ctx: moderngl.Context | None = None) -> _Renderer:
            inner.append(_Renderer(ctx))
            return inner[-1]

        factory = stage.wrap_renderer_factory(build)
        assert factory is not None
        renderer = factory(config)
        p = stage.presenter
        assert p is not None
        records: list[FrameRecord] = []
        t_next = time.monotonic()
        while len(records) < 120:
            t_next += 1 / 75
            time.sleep(max(0.0, t_next - time.monotonic()))  # a 75 Hz frame loop
            if "t" not in newest:
                continue
            rec = FrameRecord(
                index=len(records), t=headset.host_clock(), t_sample=newest["t"], latch_to_dispatch_ms=0.2
            )
            stats = renderer.render(np.array([1.0, 0.0, 0.0, 0.0]), index=rec.index)
            stage.on_rendered(rec, stats.present)
            latency.on_rendered(rec, stats.present)
            records.append(rec)
        time.sleep(0.1)  # the last frames' vsyncs
        renderer.close()
        assert inner[0].closed and p.window is None
        return records

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        records = fresh_thread(frames)
    finally:
        stop.set()
        th.join(2)
    latency.close()
    assert headset.features[13] == before  # Display report restored
    assert all(
        r.presented is True and (r.present_ms or 0) >= 0 and isinstance(r.missed_vsync, int) for r in records
    )
    assert all(r.pose_to_dispatch_ms == pytest.approx(0.2) for r in records)
    assert [r.first_pixel_green for r in records] == [i % 256 for i in range(120)]
    with_latency = [r.latency for r in records if r.latency is not None]
    assert len(with_latency) > 60
    p2v = np.array([lat["present_to_vsync_ms"] for lat in with_latency[20:]], dtype=float)
    assert np.all(np.abs(p2v - delay * 1e3) < 1.0), p2v
    lat_stats, display = latency.stats()["latency"], stage.stats()["display"]
    assert isinstance(lat_stats, dict) and isinstance(display, dict)
    assert lat_stats["matched"] == len(with_latency) and display["presented"] == 120
    frames_logged, problems = read_frame_log(tmp_path / "run.frames.jsonl")
    assert len(frames_logged) == 120 and problems["bad_lines"] == 0
    assert frames_logged[5].t_present_host_s == pytest.approx(records[5].t_present)


class _Replay:
    capabilities = SourceCapabilities(virtual_clock=True, feature_reports=True, finite=True)

    def clock(self) -> float:
        return 0.0

    def latency_tester(self) -> LatencyTester | None:
        return None


class _Headless:
    """A renderer built on its own context (``ctx`` None), as a headless in-process renderer is."""

    def __init__(self, ctx: moderngl.Context | None) -> None:
        self.ctx = ctx
        self.output_texture: moderngl.Texture

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,
    ) -> RenderResult:
        raise AssertionError("not rendered in this test")

    def read_image(self) -> NDArray[np.uint8]:
        raise AssertionError("not read in this test")

    def apply(self, config: Config) -> None:
        pass

    def close(self) -> None:
        pass


def test_stage_headless_and_replay(monkeypatch: pytest.MonkeyPatch, config: Config) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    replay = _Replay()
    stage = PresentStage("auto", replay)
    latency = LatencyStage(replay, display=stage.display)
    assert latency.tracker is None  # a replay's FrameIDs belong to the recorded run's frames
    factory = stage.wrap_renderer_factory(lambda config, ctx=None: _Headless(ctx))
    assert factory is not None
    built = factory(config)
    # headless: the factory's own renderer on its own context, not wrapped to present
    assert isinstance(built, _Headless) and built.ctx is None and stage.presenter is None
    assert stage.fields(FrameRecord(index=0, t=0.0), None) == {"presented": False}
    assert {**stage.stats(), **latency.stats()} == {"display": None, "latency": None}
    latency.on_open()
    latency.close()


def test_a_frame_that_went_out_fills_the_presentation_fields() -> None:
    """The render process's present timing becomes the record's fields; a frame not presented says so."""
    stage = PresentStage("window", _Replay())
    greens: list[tuple[int, float]] = []
    stage.delivered_listeners.append(lambda green, t: greens.append((green, t)))
    rec = FrameRecord(index=300, t=10.0, t_sample=4.2, t_dispatch_host=10.001, latch_to_dispatch_ms=0.5)
    stage.on_rendered(
        rec,
        {
            "presented": True,
            "t_present": 10.0125,
            "present_ms": 3.0,
            "missed_vsync": 2,
            "dispatch_to_present_ms": 11.0,
            "first_pixel": [0, 44, 0],
            "display": {"presented": 1},
        },
    )
    assert rec.presented is True and rec.missed_vsync == 2 and rec.present_ms == 3.0 and rec.frame_id == 44
    assert rec.t_present == 10.0125 and rec.first_pixel_green == 44 and greens == [(44, 10.0125)]
    assert rec.pose_to_dispatch_ms == pytest.approx(0.5) and rec.dispatch_to_present_ms == pytest.approx(11.0)
    assert stage.presented == 1 and stage.stats() == {"display": {"presented": 1}}
    quiet = FrameRecord(index=301, t=10.1)
    stage.on_rendered(quiet, {"presented": False})
    assert quiet.presented is False and quiet.t_present is None and stage.presented == 1
