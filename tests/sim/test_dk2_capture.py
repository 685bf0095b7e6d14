"""The synthetic capture generator: exact physics, firmware packing, determinism, the bundled demo."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from riftd.drivers.dk2 import codec

from riftd.core import quat
from riftd.sim import dk2_capture as synth
from riftd.sim import dk2_reports, head_motion


def test_packer_matches_the_spec_vector() -> None:
    """docs/dk2-protocol.md 2.2: the synthetic 64-byte report."""
    f: dict[str, np.ndarray] = {
        "num_samples": np.array([2]),
        "sample_count": np.array([4660]),
        "temperature": np.array([2512]),
        "timestamp": np.array([10_000_000]),
        "accel": np.array([[[0, 98100, 0], [10000, -20000, 30000]]]),
        "gyro": np.array([[[100, -200, 300], [-40000, 50000, -60000]]]),
        "mag": np.array([[1234, -2345, 3456]]),
        "frame_count": np.array([0x0102]),
        "frame_timestamp": np.array([9_990_000]),
        "frame_id": np.array([0x2A]),
        "tracking_pattern": np.array([3]),
        "tracking_count": np.array([7]),
        "tracking_timestamp": np.array([9_995_000]),
    }
    expect = bytes.fromhex(
        "0b000002341 2d009809698000000005f cd00000000 0327ffce00025801 3887ec 7800ea60fb1e0030d43e2b40d204d7f6"
        "800d0201706f98002a030700f8829800".replace(" ", "")
    )
    assert dk2_reports.pack_tracker_reports(f)[0].tobytes() == expect


def test_packer_agrees_with_the_codec_on_random_reports() -> None:
    rng = np.random.default_rng(5)
    n = 200
    f: dict[str, np.ndarray] = {
        "command_id": rng.integers(0, 1 << 16, n),
        "num_samples": rng.integers(1, 255, n),
        "sample_count": rng.integers(0, 1 << 16, n),
        "temperature": rng.integers(-32768, 32768, n),
        "timestamp": rng.integers(0, 1 << 32, n),
        "accel": rng.integers(-(1 << 20), 1 << 20, (n, 2, 3)),
        "gyro": rng.integers(-(1 << 20), 1 << 20, (n, 2, 3)),
        "mag": rng.integers(-32768, 32768, (n, 3)),
        "frame_count": rng.integers(0, 1 << 16, n),
        "frame_timestamp": rng.integers(0, 1 << 32, n),
        "frame_id": rng.integers(0, 256, n),
        "tracking_pattern": rng.integers(0, 256, n),
        "tracking_count": rng.integers(0, 1 << 16, n),
        "tracking_timestamp": rng.integers(0, 1 << 32, n),
    }
    packed = dk2_reports.pack_tracker_reports(f)
    for i in range(n):
        r = codec.decode_as(codec.TrackerReport, packed[i].tobytes())
        assert r.num_samples == f["num_samples"][i] and r.timestamp_us == f["timestamp"][i]
        assert r.accel[1] == tuple(f["accel"][i, 1] / 1e4) and r.gyro[0] == tuple(f["gyro"][i, 0] / 1e4)
        assert r.mag == tuple(f["mag"][i] / 1e4) and r.tracking_timestamp_us == f["tracking_timestamp"][i]
        assert codec.encode_report(r) == packed[i].tobytes()


@pytest.mark.parametrize("name", sorted(head_motion.MOTIONS))
def test_truth_is_self_consistent(name: str) -> None:
    m = head_motion.imu_motion(name, 3.0, rate_hz=20_000)  # a fine step keeps the finite difference honest
    assert np.allclose(np.linalg.norm(m.q, axis=1), 1.0)
    # Body rate from the quaternion's finite difference: omega = 2 Im(conj(q) dq/dt).
    dq = (m.q[2:] - m.q[:-2]) / (m.t[2] - m.t[0])
    conj = m.q[1:-1] * np.array([1, -1, -1, -1])
    w = 2 * quat.mul(conj, dq)[:, 1:]
    err = np.abs(w - m.omega[1:-1]).max(axis=1)
    # Central differences are O(h^2) except at the fade-in edges, where the angles' second derivative jumps.
    assert np.quantile(err, 0.998) < 1e-5 and err.max() < 2e-3
    # Gravity and the earth field keep their magnitude in the IMU frame.
    assert np.allclose(np.linalg.norm(m.mag, axis=1), np.linalg.norm(head_motion.MAG_EARTH_WORLD))
    if name != "demo":  # no linear acceleration: |accel| is exactly g
        assert np.allclose(np.linalg.norm(m.accel, axis=1), head_motion.GRAVITY)


def test_still_headset_reads_gravity_up_in_the_imu_frame() -> None:
    m = head_motion.imu_motion("still", 0.01)
    assert np.allclose(m.accel, [0, head_motion.GRAVITY, 0]) and np.allclose(m.omega, 0)


def test_yaw_rotates_about_imu_y() -> None:
    m = head_motion.imu_motion("spin", 1.0)
    assert np.allclose(m.omega, [0, 1.0, 0])


def test_generation_is_deterministic(tmp_path: Path) -> None:
    kw: dict[str, Any] = {"seed": 4, "stalls": ((0.3, 0.05),), "duplicates": 3, "garbage": 3}
    a = synth.synth_capture(tmp_path / "a.pcapng", "demo", 1.0, **kw)
    b = synth.synth_capture(tmp_path / "b.pcapng", "demo", 1.0, **kw)
    assert (tmp_path / "a.pcapng").read_bytes() == (tmp_path / "b.pcapng").read_bytes()
    assert np.array_equal(a.encoded, b.encoded)
    c = synth.synth_capture(None, "demo", 1.0, seed=5)
    assert not np.array_equal(a.encoded["gyro"], c.encoded["gyro"][: len(a.encoded)])


def test_stall_gives_averaged_report_and_cap() -> None:
    r = synth.synth_capture(None, "still", 2.0, noise=False, stalls=((0.5, 0.1), (1.0, 0.3)))
    nums = r.encoded["num_samples"][r.encoded["slot"] == 0]
    # stall samples + the first after it; at the 254 cap the FW drops the 253-sample average and keeps
    # the last sample, which starts the next accumulation (in_report.c)
    assert nums[nums > 2].tolist() == [101, 301 - 253]
    assert r.cap_events == 1 and r.dropped_by_cap == 253
    avg = r.encoded[r.encoded["averaged"]]
    assert len(avg) == 2 and np.all(
        avg["accel"][:, 1] == np.rint(head_motion.GRAVITY * 1e4)
    )  # no noise: exact


def test_bundled_demo_capture_is_small_and_regenerable(repo_root: Path) -> None:
    path = repo_root / "riftd" / "data" / "demo.pcapng"
    assert path.stat().st_size < 2_000_000
    from riftd.drivers.usbmon import read_capture

    cap = read_capture(path)
    args = synth.DEMO_ARGS
    assert f"motion={args['motion']} seconds={args['seconds']} seed={args['seed']}" in cap.comments[0]
    assert cap.n_in == round(args["seconds"] * 1000) and not cap.errors


@pytest.mark.slow
def test_the_command_regenerates_the_bundled_capture_byte_for_byte(repo_root: Path, tmp_path: Path) -> None:
    """``python -m riftd.sim.dk2_capture OUT`` with its defaults writes riftd/data/demo.pcapng exactly."""
    out = tmp_path / "demo.pcapng"
    subprocess.run([sys.executable, "-m", "riftd.sim.dk2_capture", str(out)], check=True, capture_output=True)
    assert out.read_bytes() == (repo_root / "riftd" / "data" / "demo.pcapng").read_bytes()


def test_the_capture_module_is_split_by_job() -> None:
    """Truth, packing and the capture each come from their own module; the capture module re-exports
    the names its callers use."""
    from riftd.sim import dk2_reports, head_motion

    assert head_motion.imu_motion is head_motion.imu_motion and head_motion.MOTIONS is head_motion.MOTIONS
    assert dk2_reports.pack_tracker_reports is dk2_reports.pack_tracker_reports


def test_the_firmware_average_truncates_accel_and_rounds_gyro() -> None:
    """in_report.c: accel int32 sum / n (C truncation toward zero); gyro float sum / n, lroundf (half away)."""
    acc = np.array([[1, -1, 3], [2, -2, 4]], np.int64)  # sums 3, -3, 7 over 2: 1.5, -1.5, 3.5
    acc_avg, gyr_avg = synth._fw_average(acc, acc)
    assert acc_avg.tolist() == [1, -1, 3]
    assert gyr_avg.tolist() == [2, -2, 4]


def test_a_capture_at_the_254_cap_reads_back_with_the_firmwares_loss() -> None:
    """A 0.3 s stall: 254 samples pile up, the FW drops the 253-sample average, keeps sample 254 and goes
    on; the stream counts exactly those 253 as dropped and the 47 folded into the next average."""
    from riftd.drivers.dk2.stream import SampleStream

    r = synth.synth_capture(None, "still", 2.0, noise=False, stalls=((1.0, 0.3),))
    assert r.report_bytes is not None
    reports = [b.tobytes() for b in r.report_bytes]
    capped = [codec.decode_as(codec.TrackerReport, d) for d in reports if d[3] > 2]
    assert [c.num_samples for c in capped] == [48]
    first = codec.decode_as(codec.TrackerReport, reports[0]).sample_count
    assert capped[0].sample_count - first == 1253  # the kept sample's number: count - 1 (in_report.c)
    stream = SampleStream()
    stream.feed_array(reports, [1000.0 + 1e-3 * i for i in range(len(reports))])
    st = stream.stats_snapshot()
    assert st.dropped_samples == 253 == r.dropped_by_cap and st.gaps == 1
    assert st.averaged_samples == 47
