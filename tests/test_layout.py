"""The package layout contract: import rule, subpackage mapping, wheel contents."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


_MODULE_NAME = re.compile(r"^riftd(\.[A-Za-z_]\w*)+$")


def _module_of(path: Path) -> tuple[str, bool]:
    """(dotted installed name, is a package __init__) of a source file, e.g. riftd.drivers.dk2.link."""
    mapping = {"drivers": "riftd.drivers", "render": "riftd.render", "riftd": "riftd"}
    rel = path.relative_to(REPO)
    parts = [mapping[rel.parts[0]], *rel.parts[1:-1]]
    if rel.name != "__init__.py":
        parts.append(rel.stem)
    return ".".join(parts), rel.name == "__init__.py"


def _imports(path: Path) -> list[tuple[str, int]]:
    """Every module a file imports, by any route: import statements (relative ones resolved to the
    installed name, or to a '<above ...>' marker when they climb out of the top package) and module
    names given as strings (importlib.import_module, __import__, lazy registries)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    module, is_pkg = _module_of(path)
    package = module.split(".") if is_pkg else module.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                found.append((node.module or "", node.lineno))
                continue
            keep = len(package) - (node.level - 1)
            if keep < 1:
                found.append((f"<above {module} by {node.level} levels>", node.lineno))
                continue
            base = ".".join(package[:keep])
            found.append((f"{base}.{node.module}" if node.module else base, node.lineno))
        elif (
            isinstance(node, ast.Constant) and isinstance(node.value, str) and _MODULE_NAME.match(node.value)
        ):
            found.append((node.value, node.lineno))
    return found


def _is_daemon_side(mod: str, own: str) -> bool:
    """A module of the daemon side (riftd.* other than the layer itself and the data-only riftd.configs),
    or an import climbing out of the package."""
    if mod.startswith("<above"):
        return True
    if mod == "riftd" or mod.startswith("riftd."):
        shared = ("riftd.configs",)  # data files only (installed from configs/)
        return not any(mod == ok or mod.startswith(ok + ".") for ok in (own, *shared))
    return False


@pytest.mark.parametrize("layer", ["drivers", "render"])
def test_lower_layers_never_import_the_daemon(layer):
    own = f"riftd.{layer}"
    bad = []
    for path in (REPO / layer).rglob("*.py"):
        for mod, line in _imports(path):
            if _is_daemon_side(mod, own):
                bad.append(f"{path.relative_to(REPO)}:{line} imports {mod}")
    assert not bad, "\n".join(bad)


def test_the_import_scan_catches_every_route(tmp_path, monkeypatch):
    """The scanner itself: relative imports that climb out of the layer, string module names."""
    fake = REPO / "drivers" / "dk2" / "_layout_probe.py"
    cases = {
        "from ... import config": "riftd",  # riftd.config, the daemon's
        "from .... import x": "<above riftd.drivers.dk2._layout_probe by 4 levels>",
        "from .. import base": "riftd.drivers",
        "from ..base import SensorError": "riftd.drivers.base",
        "importlib.import_module('riftd.pipeline')": "riftd.pipeline",
        "import riftd.server": "riftd.server",
    }
    for code, expect in cases.items():
        monkeypatch.setattr(Path, "read_text", lambda self, code=code: code)
        assert _imports(fake) == [(expect, 1)], code
    assert _is_daemon_side("<above riftd.drivers.dk2._layout_probe by 4 levels>", "riftd.drivers")
    assert _is_daemon_side("riftd", "riftd.drivers")
    assert _is_daemon_side("riftd.pipeline", "riftd.drivers")
    assert not _is_daemon_side("riftd.drivers.base", "riftd.drivers")


def test_importing_the_lower_layers_loads_no_daemon_module():
    """Transitively: import every module of riftd.drivers and riftd.render in a fresh interpreter and
    look at what got loaded (a daemon module reached through any chain of imports shows up)."""
    code = """
import importlib, pkgutil, sys
failed = []
for top in ("riftd.drivers", "riftd.render"):
    pkg = importlib.import_module(top)
    for info in pkgutil.walk_packages(pkg.__path__, top + "."):
        try:
            importlib.import_module(info.name)
        except ImportError as exc:  # an optional third-party package missing: reported, not hidden
            failed.append(f"{info.name}: {exc}")
allowed = ("riftd.drivers", "riftd.render", "riftd.configs")
bad = sorted(m for m in sys.modules if m.startswith("riftd.") and not m.startswith(allowed))
print("BAD", bad)
print("FAILED", failed)
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "BAD []" in res.stdout, res.stdout
    assert "FAILED []" in res.stdout, res.stdout


def test_the_daemon_names_device_modules_only_in_its_composition_point():
    """riftd/ reaches DK2 code (riftd.drivers.dk2.*) only through riftd/devices.py."""
    bad = []
    for path in (REPO / "riftd").rglob("*.py"):
        if path == REPO / "riftd" / "devices.py":
            continue
        for mod, line in _imports(path):
            if mod.startswith("riftd.drivers.dk2"):
                bad.append(f"{path.relative_to(REPO)}:{line} imports {mod}")
    assert not bad, "\n".join(bad)


def test_every_python_folder_is_a_listed_package():
    import tomllib

    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    mapping = {v: k for k, v in cfg["package-dir"].items()}
    missing = []
    for init in REPO.glob("*/**/__init__.py"):
        rel = init.parent.relative_to(REPO)
        if rel.parts[0] in ("tests", ".venv", "build"):
            continue
        top = mapping.get(rel.parts[0])
        if top is None:
            continue
        name = ".".join([top, *rel.parts[1:]])
        if name not in listed:
            missing.append(name)
    assert not missing, f"add to [tool.setuptools] packages: {missing}"


def test_installed_subpackages_resolve_to_the_source_folders():
    import riftd.drivers
    import riftd.render

    assert Path(riftd.drivers.__file__).parent == REPO / "drivers"
    assert Path(riftd.render.__file__).parent == REPO / "render"


@pytest.mark.slow
def test_built_wheel_contains_subpackages_and_data(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-v",  # shows the build backend's warnings
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path),
            str(REPO),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "deprecated" not in out.stdout + out.stderr, "setuptools warns about the project metadata"
    wheel = next(tmp_path.glob("riftd-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in meta and any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "riftd/drivers/base.py" in names
    assert "riftd/render/context.py" in names
    assert not any(n.startswith(("drivers/", "render/", "configs/")) for n in names), (
        "generic top-level package"
    )
    # Installed into a bare target, the wheel imports without the source tree on the path.
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "-t", str(target), str(wheel)], check=True
    )
    code = "import riftd.drivers.base, riftd.render.context, riftd.paths as p; print(p.config_file('hmd/dk2.toml').is_file())"
    res = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env={"PYTHONPATH": str(target)},
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "True"


def test_cli_help_for_every_command():
    from riftd.cli import COMMANDS

    for cmd in [None, *COMMANDS]:
        argv = [sys.executable, "-m", "riftd"] + ([cmd] if cmd else []) + ["--help"]
        res = subprocess.run(argv, capture_output=True, text=True, cwd=REPO)
        assert res.returncode == 0, (cmd, res.stderr[-1000:])
        assert "usage:" in res.stdout
