"""Without a usable EGL OpenGL 4.3 context, riftd says which Debian packages to install."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import moderngl
import pytest
from riftd.render import context


def test_missing_egl_names_the_debian_packages(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_egl(**kwargs: object) -> moderngl.Context:
        raise Exception("libEGL.so.1: cannot open shared object file")

    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    with pytest.raises(context.GLUnavailable) as err:
        context.create_context()
    msg = str(err.value)
    assert "libegl1" in msg and "libgl1-mesa-dri" in msg and "libEGL.so.1" in msg


def test_riftd_render_without_egl_is_a_clear_error_not_a_traceback(tmp_path: Path) -> None:
    # A child process whose moderngl cannot make a context, as on a machine without Mesa's EGL.
    code = (
        "import sys, moderngl\n"
        "def no_egl(**kw): raise Exception('EGL: no display')\n"
        "moderngl.create_standalone_context = no_egl\n"
        "from riftd.cli.main import main\n"
        f"sys.exit(main(['render', '--scene', 'spheres', '--out', {str(tmp_path / 'f.png')!r}]))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    assert "libegl1" in res.stderr and "libgl1-mesa-dri" in res.stderr
