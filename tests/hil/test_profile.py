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
