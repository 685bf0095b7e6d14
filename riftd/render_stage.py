"""The pipeline's renderer: the raycaster built from the config, living on the frame thread.

The GL context is created here, on the thread that renders (GL contexts are bound to one thread);
``apply`` turns a runtime config change into ``update_settings`` or, for a new scene, a new
raycaster.
"""

from __future__ import annotations

import math
from typing import Any

from riftd import paths
from riftd.config import HMD, Config, ConfigError

#: [render] keys that RenderSettings takes as they are ("hmd" becomes None: the HMD config's value).
_SETTING_KEYS = ("mode", "chroma", "fov", "density", "tiers", "fovea_deg", "falloff_deg", "model", "ipd_m")


def render_settings(config: Config) -> Any:
    """RenderSettings from the [render] section."""
    from riftd.render.raycaster import RenderSettings

    kwargs: dict[str, Any] = {}
    for key in _SETTING_KEYS:
        value = config[f"render.{key}"]
        if value == HMD:
            value = None
        elif key == "tiers":
            value = tuple(value)
        kwargs[key] = value
    g = config["render.gaze"]
    if g:
        tan = (math.tan(math.radians(g[0])), math.tan(math.radians(g[1])))
        kwargs["gaze"] = (tan, tan)
    return RenderSettings(**kwargs).validate()


def _load_scene(name: str) -> Any:
    from riftd.render.scene import load_scene

    return load_scene(paths.scene_file(name))


class RaycastRenderer:
    """Owns the context, the HMD model, the scene and the Raycaster for one frame thread."""

    def __init__(self, config: Config):
        from riftd.render.context import create_context
        from riftd.render.optics import Hmd
        from riftd.render.raycaster import Raycaster

        self._Raycaster = Raycaster
        self.ctx = create_context()
        self.hmd = Hmd.load(paths.config_file("hmd/dk2.toml"))
        self.scene_name = config["render.scene"]
        self.raycaster = Raycaster(self.ctx, self.hmd, _load_scene(self.scene_name), render_settings(config))

    @staticmethod
    def check_scene(name: str) -> None:
        """Refuse a scene that does not load (used by `config.set` before accepting the change)."""
        try:
            _load_scene(name)
        except Exception as exc:
            raise ConfigError("render.scene", str(exc)) from None

    def render(self, q: Any, eye_positions: Any = None, gaze: Any = None) -> Any:
        return self.raycaster.render(q, eye_positions=eye_positions, gaze=gaze)

    def read_image(self) -> Any:
        return self.raycaster.read_image()

    @property
    def output_texture(self) -> Any:
        return self.raycaster.output_texture

    def apply(self, config: Config) -> None:
        if config["render.scene"] != self.scene_name:
            self.scene_name = config["render.scene"]
            old = self.raycaster
            self.raycaster = self._Raycaster(self.ctx, self.hmd, _load_scene(self.scene_name),
                                             render_settings(config))
            release = getattr(old, "release", None)
            if release:
                release()
        else:
            self.raycaster.update_settings(render_settings(config))

    def close(self) -> None:
        release = getattr(self.raycaster, "release", None)
        if release:
            release()
        self.ctx.release()
