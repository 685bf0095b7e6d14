"""Shared fixtures: paths to the shared references and one headless GL context per session."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
BROAD = SHARED / "data" / "broad"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def broad_dir() -> Path:
    if not (BROAD / "07_undisturbed_fast_rotation_B.hdf5").exists():
        pytest.skip(f"BROAD trials not found at {BROAD}")
    return BROAD


@pytest.fixture(scope="session")
def gl_ctx():
    """A standalone EGL context. Fails (does not skip) with the package hint when EGL is missing."""
    from riftd.render.context import create_context

    ctx = create_context()
    yield ctx
    ctx.release()
