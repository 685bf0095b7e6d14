"""The package layout contract: the layers and the import edges allowed between them, the installed
mapping of the source folders, the size limits, and the wheel's contents (docs/architecture.md)."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: The layers and what each may import (besides itself, ``riftd`` for its version constants, and the
#: data packages riftd.configs and riftd.data). The order is bottom to top.
ALLOWED: dict[str, frozenset[str]] = {
    "riftd.core": frozenset(),
    "riftd.drivers": frozenset({"riftd.core"}),
    "riftd.render": frozenset({"riftd.core"}),
    "riftd.tracking": frozenset({"riftd.core"}),
    "riftd.outputs": frozenset({"riftd.core"}),
    "riftd.latency": frozenset({"riftd.core", "riftd.drivers", "riftd.render"}),
    "riftd.daemon": frozenset(
        {"riftd.core", "riftd.drivers", "riftd.render", "riftd.tracking", "riftd.latency"}
    ),
    "riftd.api": frozenset({"riftd.core", "riftd.tracking"}),
    "riftd.hil": frozenset(
        {"riftd.core", "riftd.drivers", "riftd.render", "riftd.tracking", "riftd.latency"}
    ),
    "riftd.sim": frozenset({"riftd.core", "riftd.drivers", "riftd.tracking", "riftd.latency", "riftd.hil"}),
    "riftd.cli": frozenset(
        {
            "riftd.core",
            "riftd.drivers",
            "riftd.render",
            "riftd.tracking",
            "riftd.outputs",
            "riftd.latency",
            "riftd.daemon",
            "riftd.api",
            "riftd.hil",
            "riftd.sim",
        }
    ),
}
DATA = ("riftd.configs", "riftd.data")
#: Device families: only these layers name one (the rest speak riftd.core.sensor, the neutral interface).
FAMILIES = ("riftd.drivers.dk2",)
FAMILY_USERS = ("riftd.drivers", "riftd.latency", "riftd.hil", "riftd.sim", "riftd.cli")
#: Size limits (docs/architecture.md names each exception and why).
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80
SIZE_EXCEPTIONS: dict[str, str] = {}

SOURCE_ROOTS = {"riftd": "riftd", "drivers": "riftd.drivers", "render": "riftd.render"}
_MODULE_REF = re.compile(r"^(riftd(?:\.[A-Za-z_]\w*)+)(?::[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)?$")


def _module_of(path: Path) -> tuple[str, bool]:
    """(dotted installed name, is a package __init__) of a source file, e.g. riftd.drivers.dk2.link."""
    rel = path.relative_to(REPO)
    parts = [SOURCE_ROOTS[rel.parts[0]], *rel.parts[1:-1]]
    if rel.name != "__init__.py":
        parts.append(rel.stem)
    return ".".join(parts), rel.name == "__init__.py"


def _imports(path: Path, text: str | None = None) -> list[tuple[str, int]]:
    """Every riftd module a file imports, by any route: import statements (relative ones resolved to the
    installed name, or to a '<above ...>' marker when they climb out of the top package) and module
    names given as strings (``riftd.x.y`` and the registries' ``riftd.x.y:attr``)."""
    tree = ast.parse(path.read_text() if text is None else text, filename=str(path))
    module, is_pkg = _module_of(path)
    package = module.split(".") if is_pkg else module.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
                # `from riftd.x import y` may import the module riftd.x.y
                found += [(f"{base}.{a.name}", node.lineno) for a in node.names]
                continue
            keep = len(package) - (node.level - 1)
            if keep < 1:
                found.append((f"<above {module} by {node.level} levels>", node.lineno))
                continue
            base = ".".join(package[:keep])
            base = f"{base}.{node.module}" if node.module else base
            found += [(f"{base}.{a.name}", node.lineno) for a in node.names]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            m = _MODULE_REF.match(node.value)
            if m and _layer(m.group(1)) is not None:  # not "riftd.sock", "riftd.toml", ...
                found.append((m.group(1), node.lineno))
    return [(mod, line) for mod, line in found if mod == "riftd" or mod.startswith(("riftd.", "<above"))]


def _layer(mod: str) -> str | None:
    """The layer a dotted riftd name belongs to (None: the top package or a data package)."""
    for layer in ALLOWED:
        if mod == layer or mod.startswith(layer + "."):
            return layer
    return None


def _violation(own: str, mod: str) -> str | None:
    """Why ``own`` (a module) may not import ``mod``, or None when it may."""
    if mod.startswith("<above"):
        return "climbs out of the package"
    if mod in ("riftd", "riftd.__version__", "riftd.PROTOCOL_VERSION") or mod.startswith(DATA):
        return None
    mine, theirs = _layer(own), _layer(mod)
    if theirs is None:
        return f"{mod} is in no layer"
    assert mine is not None, own
    if theirs != mine and theirs not in ALLOWED[mine]:
        return f"{mine} may not import {theirs}"
    if mod.startswith(FAMILIES) and not own.startswith(FAMILY_USERS):
        return f"{mine} speaks the device-neutral interface (riftd.core.sensor), not a device family"
    return None


def _source_files() -> list[Path]:
    return sorted(p for top in SOURCE_ROOTS for p in (REPO / top).rglob("*.py"))


def test_every_import_follows_the_declared_edges() -> None:
    bad = []
    for path in _source_files():
        own, _ = _module_of(path)
        if own in ("riftd", "riftd.__main__"):
            continue  # the entry point: it imports riftd.cli
        for mod, line in _imports(path):
            why = _violation(own, mod)
            if why:
                bad.append(f"{path.relative_to(REPO)}:{line} imports {mod}: {why}")
    assert not bad, "\n".join(bad)


def test_every_source_file_is_in_a_layer() -> None:
    loose = [
        str(p.relative_to(REPO))
        for p in _source_files()
        if _layer(_module_of(p)[0]) is None
        and not _module_of(p)[0].startswith(("riftd.__main__", *DATA))
        and _module_of(p)[0] != "riftd"
    ]
    assert not loose, f"files outside every layer: {loose}"


def test_riftd_top_level_is_layer_packages() -> None:
    entries = sorted(p.name for p in (REPO / "riftd").iterdir() if p.name != "__pycache__")
    packages = {layer.split(".")[1] for layer in ALLOWED if layer.count(".") == 1} - {"drivers", "render"}
    assert set(entries) <= packages | {"__init__.py", "__main__.py", "data"}, entries


def test_the_import_scan_catches_every_route(monkeypatch: pytest.MonkeyPatch) -> None:
    """The scanner itself: relative imports that climb out of the layer, string module names."""
    fake = REPO / "drivers" / "dk2" / "_layout_probe.py"
    cases = {
        "from ... import daemon": "riftd.daemon",
        "from .... import x": "<above riftd.drivers.dk2._layout_probe by 4 levels>",
        "from .. import base": "riftd.drivers.base",
        "from ..registry import SourceSpec": "riftd.drivers.registry.SourceSpec",
        "importlib.import_module('riftd.daemon.pipeline')": "riftd.daemon.pipeline",
        "SOURCES = {'x': 'riftd.api.server:Server'}": "riftd.api.server",
        "import riftd.api.server": "riftd.api.server",
    }
    for code, expect in cases.items():
        assert _imports(fake, code) == [(expect, 1)], code
    own = "riftd.drivers.dk2._layout_probe"
    assert _violation(own, "<above riftd.drivers.dk2._layout_probe by 4 levels>")
    assert _violation(own, "riftd.daemon.pipeline")
    assert _violation("riftd.daemon.pipeline", "riftd.drivers.dk2.codec")
    assert _violation("riftd.hil.runner", "riftd.sim.panel")
    assert _violation("riftd.api.server", "riftd.daemon.pipeline")
    assert not _violation(own, "riftd.core.sensor")
    assert not _violation("riftd.sim.panel", "riftd.hil.panel")
    assert not _violation("riftd.cli.main", "riftd.sim.dk2")


def test_importing_the_lower_layers_loads_no_upper_module() -> None:
    """Transitively: import every module of the bottom layers in a fresh interpreter and look at what got
    loaded (a module of a higher layer reached through any chain of imports shows up)."""
    code = """
import importlib, pkgutil, sys
failed = []
for top in ("riftd.core", "riftd.drivers", "riftd.render"):
    pkg = importlib.import_module(top)
    for info in pkgutil.walk_packages(pkg.__path__, top + "."):
        try:
            importlib.import_module(info.name)
        except ImportError as exc:  # an optional third-party package missing: reported, not hidden
            failed.append(f"{info.name}: {exc}")
allowed = ("riftd.core", "riftd.drivers", "riftd.render", "riftd.configs")
bad = sorted(m for m in sys.modules if m.startswith("riftd.") and not m.startswith(allowed))
print("BAD", bad)
print("FAILED", failed)
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "BAD []" in res.stdout, res.stdout
    assert "FAILED []" in res.stdout, res.stdout


def _sizes() -> tuple[list[str], list[str]]:
    modules, functions = [], []
    for path in _source_files():
        rel = str(path.relative_to(REPO))
        text = path.read_text()
        n = text.count("\n")
        if n > MAX_MODULE_LINES and rel not in SIZE_EXCEPTIONS:
            modules.append(f"{rel}: {n} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = (node.end_lineno or node.lineno) - node.lineno + 1
                key = f"{rel}:{node.name}"
                if length > MAX_FUNCTION_LINES and key not in SIZE_EXCEPTIONS:
                    functions.append(f"{key}: {length} lines")
    return modules, functions


def test_no_module_or_function_over_the_size_limits() -> None:
    modules, functions = _sizes()
    assert not modules and not functions, "\n".join(modules + functions)


def test_size_exceptions_are_documented() -> None:
    text = (REPO / "docs" / "architecture.md").read_text()
    missing = [key for key in SIZE_EXCEPTIONS if key not in text]
    assert not missing, f"docs/architecture.md does not name: {missing}"


def test_every_python_folder_is_a_listed_package() -> None:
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


def test_installed_subpackages_resolve_to_the_source_folders() -> None:
    import riftd.drivers
    import riftd.render

    assert Path(riftd.drivers.__file__).parent == REPO / "drivers"
    assert Path(riftd.render.__file__).parent == REPO / "render"


@pytest.mark.slow
def test_built_wheel_contains_subpackages_and_data(tmp_path: Path) -> None:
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
    assert "is absent from the `packages` configuration" not in out.stdout + out.stderr, (
        "a data folder unlisted"
    )
    wheel = next(tmp_path.glob("riftd-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in meta and any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "riftd/drivers/dk2/codec.py" in names
    assert "riftd/render/context.py" in names
    assert "riftd/core/sensor.py" in names
    assert "riftd/configs/scenes/models/furniture.glb" in names
    assert not any(n.startswith(("drivers/", "render/", "configs/")) for n in names), (
        "generic top-level package"
    )
    # Installed into a bare target, the wheel imports without the source tree on the path.
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "-t", str(target), str(wheel)], check=True
    )
    code = (
        "import riftd.drivers.dk2.codec, riftd.render.context, riftd.core.paths as p; "
        "print(p.config_file('hmd/dk2.toml').is_file())"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env={"PYTHONPATH": str(target)},
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "True"


def test_cli_help_for_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    from riftd.cli.main import COMMANDS, main

    # the entry point as installed, once; each command's help through the same main() in-process
    res = subprocess.run([sys.executable, "-m", "riftd", "--help"], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0 and "usage:" in res.stdout, res.stderr[-1000:]
    for cmd in COMMANDS:
        with pytest.raises(SystemExit) as exit_:
            main([cmd, "--help"])
        out = capsys.readouterr()
        assert exit_.value.code == 0, (cmd, out.err[-1000:])
        assert "usage:" in out.out and f"riftd {cmd}" in out.out, cmd


def _sleeps_outside_realtime(path: Path) -> list[int]:
    """Lines of ``time.sleep`` calls in a test file that are not inside a test marked realtime."""
    tree = ast.parse(path.read_text())
    module_marked = any(
        isinstance(n, ast.Assign)
        and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in n.targets)
        and "realtime" in ast.unparse(n.value)
        for n in tree.body
    )
    marked = [
        (fn.lineno, fn.end_lineno or fn.lineno)
        for fn in tree.body
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef)
        and any("realtime" in ast.unparse(d) for d in fn.decorator_list)
    ]
    return [
        node.lineno
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and ast.unparse(node.func) in ("time.sleep", "sleep")
        and not module_marked
        and not any(a <= node.lineno <= b for a, b in marked)
    ]


def test_tests_sleep_only_when_marked_realtime() -> None:
    """Tests run on injected clocks and events; only a test marked realtime may wait on the wall clock."""
    bad = [
        f"{p.relative_to(REPO)}:{line}"
        for p in sorted((REPO / "tests").rglob("*.py"))
        for line in _sleeps_outside_realtime(p)
    ]
    assert not bad, "time.sleep outside a realtime test: " + ", ".join(bad)
