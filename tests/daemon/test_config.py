"""Configuration: layers, and refusal of unknown keys, wrong types and out-of-range values."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from riftd.render.settings import CHROMAS, TEMPORALS

from riftd.core.errors import ConfigError, UserError
from riftd.daemon.config import SCHEMA, Config
from riftd.daemon.render_process import render_settings


def write(tmp_path: Path, text: str, name: str = "riftd.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_defaults_hold_every_key(config: Config) -> None:
    for section, keys in SCHEMA.items():
        for key in keys:
            config[f"{section}.{key}"]
    assert config["render.fps"] == 75 and config["tracking.mode"] in ("6d", "9d")
    assert config["hmd.accel_range_g"] == 8  # wider than the DK2's power-on 4 g: fast translation clips less


@pytest.mark.parametrize(
    ("text", "key", "reason", "line"),
    [
        ('[render]\nmode = "adaptive"\nmdoe = "full"\n', "render.mdoe", "unknown key", 3),
        ('[rendr]\nmode = "full"\n', "rendr", "unknown section", 1),
        ('[render]\nfps = "fast"\n', "render.fps", "expected a frame rate", 2),
        ("[render]\nfps = 0\n", "render.fps", "out of range", 2),
        ("[render]\ndensity = 9.5\n", "render.density", "out of range", 2),
        ("[render]\ndensity = true\n", "render.density", "expected a number", 2),
        ('[tracking]\nmode = "12d"\n', "tracking.mode", "not one of", 2),
        ("[render]\ntiers = [30.0, 20.0]\n", "render.tiers", "ascending", 2),
        ("[server]\nmax_clients = 4\n", "server.max_clients", "out of range", 2),
        ("render = 3\n", "render", "expected a table", None),
        ("[hmd]\naccel_range_g = 3\n", "hmd.accel_range_g", "expected 2, 4, 8 or 16", 2),
        ("[hmd]\naccel_range_g = 8.0\n", "hmd.accel_range_g", "expected 2, 4, 8 or 16", 2),
    ],
)
def test_bad_files_are_refused_with_file_key_and_reason(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, text: str, key: str, reason: str, line: int | None
) -> None:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    (tmp_path / "riftd").mkdir()
    path = write(tmp_path / "riftd", text)
    with pytest.raises(ConfigError) as err:
        Config.load()  # picks up the user file
    e = err.value
    assert e.key == key and reason in e.reason and e.source == str(path)
    if line:
        assert e.line == line and f"{path}:{line}: {key}" in str(e)


def test_toml_syntax_error_names_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, "[render\nmode = ")
    with pytest.raises(ConfigError, match=str(path)):
        Config.load(path)


def test_layers_cli_over_config_file_over_defaults(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    (tmp_path / "xdg" / "riftd").mkdir(parents=True)
    write(tmp_path / "xdg" / "riftd", '[render]\nmode = "full"\nchroma = "rgb"\n')
    c = Config.load()
    assert c["render.mode"] == "full" and c["render.chroma"] == "rgb" and c["render.fps"] == 75
    other = write(tmp_path, '[render]\nmode = "foveated"\n', "other.toml")
    c = Config.load(other, {"render.fps": "max", "render.chroma": None})
    assert c["render.mode"] == "foveated"  # --config replaces the user file...
    assert c["render.chroma"] == "resample"  # ...so its chroma does not apply
    assert c["render.fps"] == "max"  # CLI flags beat both
    with pytest.raises(ConfigError, match=r"render\.fps"):
        Config.load(other, {"render.fps": 5000})


def test_runtime_set_uses_the_same_validator(config: Config) -> None:
    with pytest.raises(ConfigError) as from_set:
        config.set({"render.density": 9.5})
    assert "out of range" in from_set.value.reason
    with pytest.raises(ConfigError, match="only be set at start"):
        config.set({"server.socket": "/tmp/x"})
    with pytest.raises(ConfigError, match="unknown key"):
        config.set({"render.nope": 1})
    assert config.set({"render": {"mode": "full"}, "render.fps": 30}) == {
        "render": {"mode": "full", "fps": 30}
    }
    assert config["render.mode"] == "full" and config["render.fps"] == 30


def test_every_raycaster_chroma_is_a_config_choice(config: Config) -> None:
    assert config["render.chroma"] == "resample"  # the default: CA corrected at no extra rays
    for chroma in CHROMAS:
        config.set({"render.chroma": chroma})
        assert render_settings(config).chroma == chroma
    with pytest.raises(ConfigError, match=r"render\.chroma"):
        config.set({"render.chroma": "blue"})


def test_every_raycaster_temporal_is_a_config_choice_settable_at_runtime(config: Config) -> None:
    assert config["render.temporal"] == "off"  # the bundled default (configs/riftd.toml says why)
    config.set({"render.mode": "full"})
    for temporal in TEMPORALS:
        assert config.set({"render.temporal": temporal}) == {"render": {"temporal": temporal}}
        assert render_settings(config).temporal == temporal
    with pytest.raises(ConfigError, match=r"render\.temporal.*'on' is not one of"):
        config.set({"render.temporal": "on"})


def test_cli_refuses_a_bad_config_at_start(tmp_path: Path) -> None:
    path = write(tmp_path, "[render]\nfps = -3\n")
    res = subprocess.run(
        [sys.executable, "-m", "riftd", "replay", "--config", str(path), "--no-render"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2
    assert f"{path}:2: render.fps" in res.stderr and "out of range" in res.stderr


def test_every_key_has_the_value_type_its_validator_returns() -> None:
    """Config.__getitem__'s typed key groups and SCHEMA agree: every key is in exactly one group, and
    the bundled default of each key is of that group's type (the type checker trusts the groups)."""
    from typing import get_args

    from riftd.daemon import config as cfg

    groups: dict[str, tuple[type, ...]] = {
        "StrKey": (str,),
        "BoolKey": (bool,),
        "FloatKey": (float,),
        "IntKey": (int,),
        "HmdNumberKey": (float, str),
        "BudgetKey": (float, str),
        "FpsKey": (int, str),
        "ThreadsKey": (int, str),
        "GazeKey": (list,),
        "TiersKey": (list, str),
    }
    seen: dict[str, str] = {}
    for name, types in groups.items():
        for key in get_args(getattr(cfg, name)):
            assert key not in seen, f"{key} is in {seen[key]} and {name}"
            seen[key] = name
            value = Config.load(None)[key]
            assert isinstance(value, types) and (bool not in types) == (not isinstance(value, bool)), (
                key,
                value,
            )
    schema_keys = {f"{s}.{k}" for s, keys in cfg.SCHEMA.items() for k in keys}
    assert set(seen) == schema_keys


def test_run_and_replay_take_temporal_on_the_command_line() -> None:
    from riftd.cli.main import build_parser
    from riftd.cli.service import load_config

    for command in ("run", "replay"):
        ns = build_parser().parse_args([command, "--temporal", "accumulate", "--mode", "full"])
        assert load_config(ns)["render.temporal"] == "accumulate"
    ns = build_parser().parse_args(["replay", "--temporal", "on"])
    with pytest.raises(UserError, match=r"command line.*render\.temporal"):
        load_config(ns)
