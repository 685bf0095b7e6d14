"""A scene past the config's scene bounds ([render] mesh_max_triangles, mesh_max_mib) is refused with
the bound and its key named, one line, wherever riftd loads it: `config.set` over the socket, the render
process's start, `riftd scene info` and `riftd render` offline (the user file or --config); a scene
under the bound loads."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from riftd.daemon.config import Config
from riftd.daemon.render_process import RaycastRenderer, RenderProcess
from tests.support.scenes import fan_scene

from .conftest import HANG_GUARD_S, MakeRaw, Serve, StandInPipeline, child_env

#: Two triangles at most; a fan of three is over it (in triangles, not in vertices).
LOWERED = "[render]\nmesh_max_triangles = 2\n"
NAMED = "bound of 2, set by render.mesh_max_triangles"


def _config_file(folder: Path) -> Path:
    path = folder / "low.toml"
    path.write_text(LOWERED)
    return path


def _riftd(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "riftd", *args],
        capture_output=True,
        text=True,
        timeout=HANG_GUARD_S * 3,
        env=child_env(tmp_path),
        check=False,
    )


def _one_line_refusal(r: subprocess.CompletedProcess[str], *expect: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    for e in expect:
        assert e in lines[0], lines[0]


def test_config_set_over_the_lowered_bound_is_one_line_naming_it(
    served: Serve, raw: MakeRaw, tmp_path: Path
) -> None:
    config = Config.load(_config_file(tmp_path), user_file=Path("/nonexistent/riftd.toml"))
    pipe = StandInPipeline(render_check=RaycastRenderer.check_scene, config=config)
    _, path, _ = served(pipeline=pipe)
    c = raw(path, timeout=HANG_GUARD_S)
    err = c.request("config.set", {"render.scene": str(fan_scene(tmp_path / "over", 3))})["error"]
    assert isinstance(err, dict) and err["code"] == -32602, err
    assert NAMED in str(err["message"]) and "\n" not in str(err["message"]), err
    under = str(fan_scene(tmp_path / "under", 2))
    assert "result" in c.request("config.set", {"render.scene": under})
    assert pipe.config["render.scene"] == under
    err = c.request("config.set", {"render.mesh_max_triangles": 10**7})["error"]
    assert isinstance(err, dict) and "can only be set at start" in str(err["message"]), err


def test_scene_info_offline_takes_the_bound_from_config_or_the_user_file(tmp_path: Path) -> None:
    over = str(fan_scene(tmp_path / "over", 3))
    _one_line_refusal(_riftd(tmp_path, "scene", "info", over, "--config", str(_config_file(tmp_path))), NAMED)
    r = _riftd(tmp_path, "scene", "info", over)  # the bundled bound: three triangles load
    assert r.returncode == 0 and "3 triangles" in r.stdout, r.stderr[-2000:]
    user = tmp_path / "config" / "riftd"  # child_env's XDG_CONFIG_HOME
    user.mkdir(parents=True)
    (user / "riftd.toml").write_text(LOWERED)
    _one_line_refusal(_riftd(tmp_path, "scene", "export", over, "--out", str(tmp_path / "t.npy")), NAMED)
    r = _riftd(tmp_path, "scene", "info", str(fan_scene(tmp_path / "under", 2)))
    assert r.returncode == 0 and "2 triangles" in r.stdout, r.stderr[-2000:]


def test_riftd_render_refuses_a_scene_over_the_bound_before_any_gl(tmp_path: Path) -> None:
    over = str(fan_scene(tmp_path / "over", 3))
    r = _riftd(
        tmp_path,
        "render",
        "--scene",
        over,
        "--config",
        str(_config_file(tmp_path)),
        "--out",
        str(tmp_path / "f.png"),
    )
    _one_line_refusal(r, "scene:", NAMED)
    assert not (tmp_path / "f.png").exists()


@pytest.mark.gl
@pytest.mark.slow
def test_the_render_process_does_not_start_on_a_scene_over_the_bound(tmp_path: Path) -> None:
    cfg = _config_file(tmp_path)
    cfg.write_text(LOWERED + f'scene = "{fan_scene(tmp_path / "over", 3)}"\n')
    config = Config.load(cfg, user_file=Path("/nonexistent/riftd.toml"))
    with pytest.raises(RuntimeError) as info:
        RenderProcess(config).close()
    assert NAMED in str(info.value) and "\n" not in str(info.value), info.value
