"""The scene bounds as riftd.toml keys ([render] mesh_max_triangles, mesh_max_mib): defaults, range
checks, start-only, and the `config.set` check of render.scene through the daemon's own composition
(RuntimeConfig with the renderer factory's check, a process of its own) under a lowered bound."""

from __future__ import annotations

from pathlib import Path

import pytest
from riftd.render.mesh_data import MeshLimits

from riftd.core.errors import ConfigError
from riftd.daemon.config import Config
from riftd.daemon.runtime_config import RuntimeConfig
from riftd.daemon.scene_bounds import mesh_limits
from riftd.daemon.supervisor import SupervisedRenderers
from tests.support.scenes import fan_scene

NO_USER_FILE = Path("/nonexistent/riftd.toml")


def lowered(tmp_path: Path, text: str) -> Config:
    path = tmp_path / "riftd.toml"
    path.write_text(text)
    return Config.load(path, user_file=NO_USER_FILE)


def test_the_bundled_bounds_are_mesh_limits_defaults_and_each_names_its_key() -> None:
    limits = mesh_limits(Config.load(None, user_file=NO_USER_FILE))
    assert (limits.max_triangles, limits.max_bytes) == (MeshLimits().max_triangles, MeshLimits().max_bytes)
    assert (limits.triangles_setting, limits.bytes_setting) == (
        "render.mesh_max_triangles",
        "render.mesh_max_mib",
    )


def test_a_lowered_bound_reaches_mesh_limits(tmp_path: Path) -> None:
    limits = mesh_limits(lowered(tmp_path, "[render]\nmesh_max_triangles = 2\nmesh_max_mib = 3\n"))
    assert (limits.max_triangles, limits.max_bytes) == (2, 3 << 20)


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("mesh_max_triangles = 0", "out of range"),
        ("mesh_max_triangles = 50000001", "out of range"),
        ("mesh_max_triangles = 2.5", "expected an integer"),
        ("mesh_max_mib = 16385", "out of range"),
        ("mesh_max_mib = true", "expected a integer"),
    ],
)
def test_bounds_out_of_range_are_refused_with_file_line_and_key(
    tmp_path: Path, line: str, reason: str
) -> None:
    with pytest.raises(ConfigError) as info:
        lowered(tmp_path, f"[render]\n{line}\n")
    key = line.split(" =")[0]
    assert f"riftd.toml:2: render.{key}" in str(info.value) and reason in str(info.value)


def test_the_bounds_cannot_be_changed_by_config_set() -> None:
    config = Config.load(None, user_file=NO_USER_FILE)
    for key in ("render.mesh_max_triangles", "render.mesh_max_mib"):
        with pytest.raises(ConfigError, match="can only be set at start"):
            RuntimeConfig(config).change({key: 10**7})
    assert config["render.mesh_max_triangles"] == MeshLimits().max_triangles


@pytest.mark.slow
def test_config_set_scene_is_checked_under_the_lowered_bounds(tmp_path: Path) -> None:
    """The daemon's chain: RuntimeConfig.change -> the renderer factory's check_scene (a process of its
    own) with the config's bounds. Over the bound: refused, the bound and its key named, nothing
    applied; under it: accepted."""
    rc = RuntimeConfig(lowered(tmp_path, "[render]\nmesh_max_triangles = 2\nmesh_max_mib = 1\n"))
    check = SupervisedRenderers().check_scene
    with pytest.raises(ConfigError) as info:
        rc.change({"render.scene": str(fan_scene(tmp_path / "a", 3))}, check)
    msg = str(info.value)
    assert "bound of 2, set by render.mesh_max_triangles" in msg and "\n" not in msg, msg
    assert rc.current.version == 0 and rc.config["render.scene"] == "spheres"
    big = tmp_path / "b"
    scene = fan_scene(big, 1)
    with open(big / "fan1.obj", "ab") as f:
        f.truncate((1 << 20) + 1)  # sparse: refused on its size before it is read
    with pytest.raises(ConfigError) as info:
        rc.change({"render.scene": str(scene)}, check)
    assert "1 MiB) of mesh files, set by render.mesh_max_mib" in str(info.value), str(info.value)
    ok = fan_scene(tmp_path / "c", 2)
    change = rc.change({"render.scene": str(ok)}, check)
    assert change.changes == {"render": {"scene": str(ok)}} and rc.config["render.scene"] == str(ok)
