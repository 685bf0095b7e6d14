"""Where riftd finds its bundled files (configs, the demo capture) and the user's files (XDG)."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path


def config_file(relative: str) -> Path:
    """A file shipped under configs/ (installed as riftd.configs), e.g. ``hmd/dk2.toml``."""
    return Path(str(resources.files("riftd.configs").joinpath(relative)))


def scene_file(name_or_path: str) -> Path:
    """A scene by bundled name (``spheres``) or by path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or os.sep in name_or_path:
        return p
    return config_file(f"scenes/{name_or_path}.toml")


def bundled_capture() -> Path:
    """The small synthetic DK2 capture that `make demo` replays."""
    return Path(str(resources.files("riftd.data").joinpath("demo.pcapng")))


def runtime_dir() -> Path:
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base:
        return Path(base) / "riftd"
    return Path(f"/tmp/riftd-{os.getuid()}")


def default_socket() -> Path:
    env = os.environ.get("RIFTD_SOCKET")
    return Path(env) if env else runtime_dir() / "riftd.sock"


def user_config() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "riftd" / "riftd.toml"
