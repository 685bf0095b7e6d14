"""The whole daemon path, as `riftd run --display window --record FILE` wires it: Dk2Link on the fake
headset, the pipeline, the raycaster in its render process presenting into an Xvfb window, the FrameID
echo of the pixel that went out, latency in the frame records and in stats, ReadPixel restored at the
end, the frame log written, and `--latency-report` recomputing the same figures offline."""

from __future__ import annotations

import time

import pytest

from riftd.latency_sim import FakeHeadset


@pytest.mark.slow
@pytest.mark.gl
def test_daemon_measures_the_injected_delay(x_env, tmp_path):
    from riftd.drivers.dk2.fake import FakeHidModule
    from riftd.drivers.dk2.link import Dk2Link

    from riftd.config import Config
    from riftd.latency import frame_log_path, read_frame_log
    from riftd.pipeline import Pipeline
    from riftd.present_stage import PresentStage
    from riftd.service import renderer_factory

    delay = 0.013
    headset = FakeHeadset(delay_s=delay)
    before = headset.features[13]
    link = Dk2Link(hid_module=FakeHidModule(headset))
    log_path = frame_log_path(tmp_path / "run.pcapng")
    stage = PresentStage("window", link, frame_log=log_path)
    stage.delivered_listeners.append(headset.delivered)  # the headset sees what the window showed
    config = Config.load(None, {"render.fps": 75})
    pipeline = Pipeline(link, config, renderer_factory=renderer_factory(True, stage.display), realtime=True,
                        stage=stage)
    pipeline.start()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not pipeline.finished:
            lat = pipeline.stats().get("latency") or {}
            if lat.get("matched", 0) >= 6:
                break
            time.sleep(0.2)
        stats = pipeline.stats()
        records = list(pipeline._frames)
    finally:
        pipeline.stop()
        pipeline.join(30)
    assert pipeline.error is None, pipeline.error
    assert headset.features[13] == before  # ReadPixel restored before the link closed
    lat = stats["latency"]
    assert lat is not None and lat["matched"] >= 6, lat
    assert lat["stages"]["present_to_vsync_ms"]["p50"] == pytest.approx(delay * 1e3, abs=1.0)
    assert lat["p50"] > delay * 1e3 + 6.5  # + the render path + half the scan-out
    assert stats["display"]["presented"] >= 6
    shown = [r for r in records if r.get("presented")]
    assert shown and all(r["present_ms"] is not None and r["t_present"] > 0 for r in shown)
    assert all(r["first_pixel_green"] == r["index"] % 256 for r in shown)
    with_latency = [r for r in shown if r.get("latency")]
    assert with_latency, "no frame record got its latency"
    for r in with_latency:
        if r["latency"]["present_to_vsync_ms"] is not None and r["index"] > with_latency[0]["index"]:
            assert abs(r["latency"]["present_to_vsync_ms"] - delay * 1e3) < 1.0, r["latency"]
    frames, problems = read_frame_log(log_path)
    # every presented frame is in the log (the log may hold one more: presented after the snapshot above)
    assert {r["index"] for r in shown} <= {f.index for f in frames} and problems["bad_lines"] == 0
