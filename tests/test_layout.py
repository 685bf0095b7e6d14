"""The package layout contract: import rule, subpackage mapping, wheel contents."""

from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.module, node.lineno))
    return found


@pytest.mark.parametrize("layer", ["drivers", "render"])
def test_lower_layers_never_import_the_daemon(layer):
    own = f"riftd.{layer}"
    bad = []
    for path in (REPO / layer).rglob("*.py"):
        for mod, line in _imports(path):
            if mod == "riftd" or (mod.startswith("riftd.") and not mod.startswith(own)):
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
