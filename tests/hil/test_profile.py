"""Profile validation: file:line:key errors, and refusal of profiles the rig cannot follow."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from riftd.drivers.rig import AxisLimits

from riftd.hil.profile import ProfileError, check_against_rig, load_profile

REPO = Path(__file__).resolve().parents[2]
SWEEP = REPO / "configs" / "hil" / "sweep-60s.toml"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "p.toml"
    p.write_text(text)
    return p


def test_bundled_profile_is_about_a_minute_within_45_deg() -> None:
    p = load_profile(SWEEP)
    assert 45 < p.duration_s < 75
    kinds = {s.kind for s in p.steps}
    assert kinds == {"rest", "sweep", "sine", "flick", "move"}
    targets = [leg.target for s in p.steps for leg in s.legs]
    assert max(abs(v) for t in targets for v in t) <= 45 + 1e-9
    assert {i for t in targets for i in range(3) if abs(t[i]) > 10} == {0, 1, 2}  # all three axes move


@pytest.mark.parametrize(
    ("body", "where"),
    [
        ('[[step]]\nkind = "rest"\nseconds = -1\n', ":3: step[1].seconds"),
        ('[[step]]\nkind = "spin"\n', ":2: step[1].kind"),
        (
            '[[step]]\nkind = "rest"\nseconds = 1\n\n[[step]]\nkind = "sine"\naxis = "pitch"\n',
            ":5: step[2].amplitude_deg: missing",
        ),
        (
            '[[step]]\nkind = "sweep"\naxis = "yaw"\nfrom = 0\nto = 10\nrate_dps = 10\nspeed = 3\n',
            ":7: step[1].speed: unknown",
        ),
        ('[rig]\npoll_hz = 2\n[[step]]\nkind = "rest"\nseconds = 1\n', ":2: rig.poll_hz"),
        (
            '[rig]\nrange_deg = { yaw = [10, -10] }\n[[step]]\nkind = "rest"\nseconds = 1\n',
            ":2: rig.range_deg.yaw",
        ),
        (
            '[[step]]\nkind = "move"\nto = [0, 60, 0]\nrate_dps = 10\n',
            ":1: step[1] (move-1): pitch reaches 60.0",
        ),
        ("[[step]\n", ": not valid TOML"),
    ],
)
def test_errors_name_file_line_and_key(tmp_path: Path, body: str, where: str) -> None:
    path = _write(tmp_path, body)
    with pytest.raises(ProfileError) as info:
        load_profile(path)
    assert str(info.value).startswith(str(path)) and where in str(info.value), str(info.value)


def _lim(rate: float, accel: float, src: str = "$110=30000 mm/min") -> AxisLimits:
    return AxisLimits(rate, accel, -math.inf, math.inf, rate_source=src, accel_source="$120=500 mm/s^2")


def test_profile_the_rig_cannot_follow_is_refused_naming_the_setting() -> None:
    p = load_profile(SWEEP)
    ok = (_lim(600, 2000),) * 3
    check_against_rig(p, ok)  # exactly what it was made for
    with pytest.raises(
        ProfileError, match=r"needs 600 deg/s on yaw .* allows 500 deg/s \(\$110=30000 mm/min\)"
    ):
        check_against_rig(p, (_lim(500, 2000), _lim(600, 2000), _lim(600, 2000)))
    with pytest.raises(ProfileError, match=r"sine-pitch\) needs 790 deg/s\^2 on pitch .* \(\$120=500"):
        check_against_rig(p, (_lim(600, 500),) * 3)
    with pytest.raises(ProfileError, match=r"spans 90 deg .* travel of 60"):
        check_against_rig(p, ok, travel_deg=(60.0, 360.0, 360.0))


def test_rig_caps_are_read_and_checked(tmp_path: Path) -> None:
    p = load_profile(_write(tmp_path, '[rig]\nmax_rate_dps = 250\n[[step]]\nkind = "rest"\nseconds = 1\n'))
    assert p.max_rate_dps == 250 and p.max_accel_dps2 is None
    with pytest.raises(ProfileError, match=r":2: rig.max_accel_dps2: must be > 0"):
        load_profile(_write(tmp_path, '[rig]\nmax_accel_dps2 = 0\n[[step]]\nkind = "rest"\nseconds = 1\n'))


@pytest.mark.parametrize(
    ("body", "where"),
    [
        ('profile = 3\n[[step]]\nkind = "rest"\nseconds = 1\n', ":1: profile: expected a table [profile]"),
        ('[rig]\naxes = "XYZ"\n[[step]]\nkind = "rest"\nseconds = 1\n', ":2: rig.axes: expected a table"),
        ("step = [1]\n", ":?: step[1].kind: expected a [[step]] table"),
    ],
)
def test_malformed_tables_are_refused_not_crashed_on(tmp_path: Path, body: str, where: str) -> None:
    with pytest.raises(ProfileError) as info:
        load_profile(_write(tmp_path, body))
    assert where in str(info.value), str(info.value)


def test_the_latency_trigger_is_read_with_its_defaults(tmp_path: Path) -> None:
    p = load_profile(
        _write(
            tmp_path, '[latency]\ntrigger = "timer"\nperiod_s = 0.2\n[[step]]\nkind = "rest"\nseconds = 1\n'
        )
    )
    assert p.latency.as_dict() == {
        "trigger": "timer",
        "threshold_dps": 60.0,
        "period_s": 0.2,
        "white_frames": 8.0,
    }
    with pytest.raises(ProfileError, match=r":2: latency.white_frames: must be within \[1, 750\]"):
        load_profile(_write(tmp_path, '[latency]\nwhite_frames = 0\n[[step]]\nkind = "rest"\nseconds = 1\n'))


SERVO = REPO / "configs" / "hil" / "servo-30s.toml"


def test_the_bundled_servo_profile_fits_the_servo_dialect_and_the_grbl_one_does_not() -> None:
    """One profile per dialect: the servo one within hobby servos' 300 deg/s and 1500 deg/s^2, every
    kind of step on all three axes; the Grbl one (600 deg/s flicks) is refused by a servo rig, naming
    the cap."""
    from riftd.drivers.rig.servo import ServoRig

    p = load_profile(SERVO)
    assert 20 < p.duration_s < 40 and {s.kind for s in p.steps} == {"rest", "sweep", "sine", "flick", "move"}
    rig = ServoRig(
        "loop://", soft_limits_deg=p.range_deg, max_rate_dps=p.max_rate_dps, max_accel_dps2=p.max_accel_dps2
    )
    check_against_rig(p, rig.limits())
    with pytest.raises(ProfileError, match=r"needs 600 deg/s on yaw .*\[rig\] max_rate_dps"):
        check_against_rig(load_profile(SWEEP), ServoRig("loop://").limits())


def test_a_million_step_profile_is_refused_before_it_is_parsed(tmp_path: Path) -> None:
    """36 MB of TOML: refused on its size, before tomllib builds a table per step (no time asserted:
    the refusal happens before anything per step exists, which the message and the bound say)."""
    from riftd.hil.profile import MAX_PROFILE_BYTES

    p = tmp_path / "huge.toml"
    p.write_text('[[step]]\nkind = "rest"\nseconds = 1\n\n' * 1_000_000)
    assert p.stat().st_size > 30 * MAX_PROFILE_BYTES
    with pytest.raises(ProfileError, match=r"huge.toml:1: profile is over 1024 KiB"):
        load_profile(p)


def test_too_many_steps_are_refused_at_the_first_one_over(tmp_path: Path) -> None:
    from riftd.hil.profile import MAX_STEPS

    p = _write(tmp_path, '[[step]]\nkind = "rest"\nseconds = 1\n' * (MAX_STEPS + 5))
    with pytest.raises(
        ProfileError, match=rf"p.toml:{3 * MAX_STEPS + 1}: step\[{MAX_STEPS + 1}\]: .*at most"
    ):
        load_profile(p)


@pytest.mark.parametrize(
    ("step", "words"),
    [
        (
            'kind = "sine"\naxis = "yaw"\namplitude_deg = 5\nfreq_hz = 0.01\ncycles = 1e6\n',
            "cycles: 1e+06 cycles",
        ),
        ('kind = "sine"\naxis = "yaw"\namplitude_deg = 5\nfreq_hz = 20\ncycles = 50000\n', "100000 moves"),
        ('kind = "rest"\nseconds = 3600\n', "passes 4 h"),
    ],
)
def test_duration_and_moves_are_bounded_with_file_line(tmp_path: Path, step: str, words: str) -> None:
    body = "".join(f"[[step]]\n{step}\n" for _ in range(5))
    with pytest.raises(ProfileError, match=r"p.toml:\d+: step\[\d\]") as err:
        load_profile(_write(tmp_path, body))
    assert words in str(err.value), err.value


def test_stall_s_is_read_and_bounded(tmp_path: Path) -> None:
    base = '[[step]]\nkind = "rest"\nseconds = 1\n'
    assert load_profile(_write(tmp_path, "[rig]\nstall_s = 12\n" + base)).stall_s == 12
    with pytest.raises(ProfileError, match=r"p.toml:2: rig.stall_s"):
        load_profile(_write(tmp_path, "[rig]\nstall_s = 0.1\n" + base))
