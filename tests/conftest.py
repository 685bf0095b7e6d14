"""Shared fixtures: paths to the shared references and one headless GL context per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
BROAD = Path(os.environ.get("RIFTD_BROAD_DIR") or SHARED / "data" / "broad")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def broad_dir() -> Path:
    if not (BROAD / "07_undisturbed_fast_rotation_B.hdf5").exists():
        pytest.skip(f"BROAD trials not found at {BROAD}")
    return BROAD


@pytest.fixture(scope="session")
def hmd():
    """The bundled DK2 description (configs/hmd/dk2.toml). Hmd is frozen: tests vary it with ``replace``."""
    from riftd.render.optics import Hmd

    return Hmd.load()


@pytest.fixture(scope="session")
def gl_ctx():
    """A standalone EGL context. Fails (does not skip) with the package hint when EGL is missing."""
    from riftd.render.context import create_context

    ctx = create_context()
    yield ctx
    ctx.release()


# Small scenes shared by the render and presentation tests. Unlit (flat materials): those tests are
# about sampling, accounting and presentation, not shading. Line numbers matter to error-message tests.
CHEAP_SCENE = """
[materials.floor]
type = "flat"
color = [0.6, 0.6, 0.6]
checker_color = [0.2, 0.2, 0.2]
checker_scale = 0.5
[materials.ball]
type = "flat"
color = [0.8, 0.2, 0.1]
[[planes]]
normal = [0.0, 1.0, 0.0]
material = "floor"
[[spheres]]
center = [0.0, 1.2, -3.0]
radius = 1.0
material = "ball"
"""

FLAT_SCENE = """
[materials.m]
type = "flat"
color = [0.5, 0.5, 0.5]
[[spheres]]
center = [0.0, 1.6, -3.0]
radius = 1.0
material = "m"
"""


@pytest.fixture(scope="session")
def cheap_scene_toml() -> str:
    """A checkered floor and a ball: edges and texture to compare, cheap to trace."""
    return CHEAP_SCENE


@pytest.fixture(scope="session")
def flat_scene_toml() -> str:
    """One grey sphere (its radius on line 7): the smallest scene that renders something."""
    return FLAT_SCENE
