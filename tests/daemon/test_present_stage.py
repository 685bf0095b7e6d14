"""The pipeline glue: presenter opened on the frame thread, renderer on its context, frame records filled,
latency from the fake headset's FrameID, ReadPixel restored, frame log written for --latency-report."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from riftd.drivers.dk2.stream import SampleStream

from riftd.core.contracts import FrameRecord
from riftd.core.sensor import SourceCapabilities
from riftd.daemon.present_stage import PresentStage
from riftd.latency import read_frame_log
from riftd.sim.latency_headset import FakeHeadset, HidFeatures

LIVE = SourceCapabilities(feature_reports=True, latency_tester=True, reconnects=True)


class _Source(HidFeatures):
    capabilities = LIVE

    def __init__(self, headset):
        super().__init__(headset)
        self.clock = headset.clock


class _Renderer:
    def __init__(self, ctx):
        self.ctx = ctx
        self.output_texture = ctx.texture((1920, 1080), 4, np.full((1080, 1920, 4), 120, np.uint8).tobytes())
        self.closed = False

    def close(self):
        self.output_texture.release()
        self.closed = True


def test_stage_presents_fills_records_and_measures_latency(x_env, fresh_thread, tmp_path):
    delay = 13e-3
    headset = FakeHeadset(delay_s=delay)
    headset.open_path(headset.path)
    before = headset.features[13]
    stage = PresentStage(
        "window", _Source(headset), frame_log=tmp_path / "run.frames.jsonl", window_size=(216, 384)
    )
    stage.delivered_listeners.append(headset.delivered)  # the headset sees the pixel that went out
    stage.on_open()
    assert headset.read_pixel
    stream = SampleStream()
    newest = {"t": None}
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            data = headset.read(64, 50)
            if data:
                batch = stream.feed(bytes(data), headset.clock())
                stage.on_batch(batch)
                if len(batch.samples):
                    newest["t"] = float(batch.samples["t_device_s"][-1])

    def frames():
        factory = stage.wrap_renderer_factory(lambda config, ctx=None: _Renderer(ctx))
        renderer = factory(None)
        p = stage.presenter
        records = []
        t_next = time.monotonic()
        while len(records) < 120:
            t_next += 1 / 75
            time.sleep(max(0.0, t_next - time.monotonic()))
            if newest["t"] is None:
                continue
            rec = FrameRecord(
                index=len(records), t=headset.clock(), t_sample=newest["t"], latch_to_dispatch_ms=0.2
            )
            rec.update(stage(renderer, rec))
            records.append(rec)
        time.sleep(0.1)
        inner = renderer._inner
        renderer.close()
        assert inner.closed and p.window is None
        return records

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        records = fresh_thread(frames)
    finally:
        stop.set()
        th.join(2)
    stage.close()
    assert headset.features[13] == before  # Display report restored
    assert all(r.presented is True and r.present_ms >= 0 and isinstance(r.missed_vsync, int) for r in records)
    assert all(r.pose_to_dispatch_ms == pytest.approx(0.2) for r in records)
    assert [r.first_pixel_green for r in records] == [i % 256 for i in range(120)]
    with_latency = [r for r in records if r.latency is not None]
    assert len(with_latency) > 60
    p2v = np.array([r.latency["present_to_vsync_ms"] for r in with_latency[20:]])
    assert np.all(np.abs(p2v - delay * 1e3) < 1.0), p2v
    stats = stage.stats()
    assert stats["latency"]["matched"] == len(with_latency) and stats["display"]["presented"] == 120
    frames_logged, problems = read_frame_log(tmp_path / "run.frames.jsonl")
    assert len(frames_logged) == 120 and problems["bad_lines"] == 0
    assert frames_logged[5].t_present_host_s == pytest.approx(records[5].t_present)


def test_stage_headless_and_replay(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)

    class Replay:
        capabilities = SourceCapabilities(virtual_clock=True, feature_reports=True, finite=True)

        def clock(self):
            return 0.0

    stage = PresentStage("auto", Replay())
    assert stage.tracker is None  # a replay's FrameIDs belong to the recorded run's frames
    built = stage.wrap_renderer_factory(lambda config, ctx=None: ("renderer", ctx))(None)
    assert built == ("renderer", None) and stage.presenter is None  # headless: the factory's own context
    assert stage(None, FrameRecord(index=0, t=0.0)) == {"presented": False}
    assert stage.stats() == {"display": None, "latency": None}
    stage.on_open()
    stage.close()


def test_stage_takes_the_present_timing_from_a_render_process(tmp_path):
    """With the raycaster in its own process the window lives there; the stage gets its timing dict."""

    class Live:
        capabilities = LIVE

        def get_feature(self, rid):
            raise OSError("unplugged")  # ReadPixel cannot be switched on: logged, latency just stays empty

        def latency_tester(self):
            from riftd.drivers.dk2.latency_tester import ReadPixelSwitch

            return ReadPixelSwitch(self)

    stage = PresentStage("auto", Live(), frame_log=tmp_path / "f.frames.jsonl")
    stage.on_open()
    rec = FrameRecord(index=300, t=10.0, t_sample=4.2, latch_to_dispatch_ms=0.5)
    out = stage(
        object(),
        rec,
        {
            "presented": True,
            "t_present": 10.0125,
            "present_ms": 3.0,
            "missed_vsync": 1,
            "display": {"presented": 1, "missed_vsync": 1},
        },
    )
    assert out["presented"] and out["missed_vsync"] == 1 and out["frame_id"] == 44
    assert out["pose_to_dispatch_ms"] == pytest.approx(0.5) and out[
        "dispatch_to_present_ms"
    ] == pytest.approx(12.0)
    assert "latency" not in out and rec.latency is None  # set only when the frame's vsync is matched
    assert stage(object(), FrameRecord(index=301, t=10.1), {"presented": False}) == {"presented": False}
    stage.close()
    assert stage.stats()["display"] == {"presented": 1, "missed_vsync": 1}
    assert stage.stats()["latency"]["matched"] == 0
    frames, _ = read_frame_log(tmp_path / "f.frames.jsonl")
    assert [f.index for f in frames] == [300] and frames[0].t_imu_device_s == 4.2


def test_readpixel_is_switched_on_again_after_a_replug():
    """A replugged DK2 powers up with its Display defaults: Dk2Link's on_connect hook turns ReadPixel on
    again, the latency clock fit restarts, and at the end the user's original report is put back."""
    from riftd.drivers.dk2.link import Dk2Link

    from riftd.core.sensor import LinkState
    from riftd.sim.dk2 import FakeHidModule

    headset = FakeHeadset(delay_s=0.01)
    before = headset.features[13]
    link = Dk2Link(hid_module=FakeHidModule(headset), backoff_s=(0.05,))
    stage = PresentStage("auto", link, measure_latency=True)
    link.open()
    stage.on_open()  # the pipeline's call after open: idempotent with the hook's
    assert headset.read_pixel and stage.tracker.resets == 0

    def read_until(state, seconds=5.0):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            batch = link.read(timeout_s=0.02)
            if batch is not None:
                stage.on_batch(batch)
            if link.state == state:
                return True
        return False

    try:
        assert read_until(LinkState.CONNECTED)
        headset.unplug()
        assert read_until(LinkState.RECONNECTING) or link.state == LinkState.DISCONNECTED
        headset.features[13] = before  # power cycle: ReadPixel off again
        headset.replug()
        assert read_until(LinkState.CONNECTED)
        assert headset.read_pixel, "ReadPixel not switched on after the reconnect"
        assert stage.tracker.resets == 1
    finally:
        stage.close()
        link.close()
    assert headset.features[13] == before


def test_stage_leaves_the_headset_alone_without_a_display_and_names_a_bad_frame_log(tmp_path):
    from riftd.core.errors import UserError

    class Live:
        capabilities = LIVE

    assert PresentStage("none", Live()).tracker is None  # --display none: ReadPixel is not touched
    assert PresentStage("auto", Live()).tracker is not None
    with pytest.raises(UserError, match="frame log"):
        PresentStage("auto", Live(), frame_log=tmp_path / "missing-dir" / "run.frames.jsonl")
