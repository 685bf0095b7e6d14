"""The one TOML checking mechanism: riftd's config, the HMD description and scenes all report
``file:line: key: reason`` through it."""

from __future__ import annotations

from pathlib import Path

import pytest
from riftd.render.hmd_config import HmdConfigError, default_config_path, load_hmd_config
from riftd.render.scene import SceneError, parse_scene

from riftd.core.errors import ConfigError
from riftd.core.tomlschema import KeyLocator, TomlError, check_tables, read_toml, satisfies
from riftd.daemon.config import load_file

TEXT = """\
top = 1
[a]
x = 2
[a.b]
y = 3
[[items]]
v = 1
[[items]]
v = 2
w = { p = 1, q = 2 }
"""


def test_locator_finds_keys_in_tables_arrays_and_inline_tables() -> None:
    loc = KeyLocator(TEXT)
    assert loc.line(("top",)) == 1
    assert loc.line(("a", "x")) == 3 and loc.line(("a", "b", "y")) == 5
    assert loc.line(("items", 1, "v")) == 9  # the second [[items]]
    assert loc.line(("items", 1, "w", "q")) == 10
    assert loc.line(("a", "b", "nope")) == 4  # unknown key: its table's header
    assert loc.line(("nowhere",)) == 0


def test_check_tables_normalises_and_names_the_first_problem() -> None:
    schema = {"top": lambda v: int(v), "a": {"x": satisfies(lambda v: v > 0, "positive"), "b": {"y": int}}}
    data = {"top": 1.0, "a": {"x": 2, "b": {"y": 3}}}
    assert check_tables(data, schema, source="f.toml", text=TEXT) == {"top": 1, "a": {"x": 2, "b": {"y": 3}}}
    with pytest.raises(TomlError) as err:
        check_tables({"a": {"x": -1}}, schema, source="f.toml", text=TEXT)
    assert str(err.value) == "f.toml:3: a.x: must be positive, got -1"
    with pytest.raises(TomlError, match=r"f\.toml:4: a\.b\.z: unknown key \(known in \[a\.b\]: y\)"):
        check_tables({"a": {"b": {"z": 1}}}, schema, source="f.toml", text=TEXT)
    with pytest.raises(TomlError, match=r"a\.b: missing"):
        check_tables({"top": 1, "a": {"x": 1}}, schema, source="f.toml", text=TEXT, required=True)
    with pytest.raises(TomlError, match="expected a table"):
        check_tables({"a": 5}, schema, source="f.toml", text=TEXT)


def test_the_three_file_kinds_report_the_same_way(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[render]\nmode = 3\n")
    with pytest.raises(ConfigError) as c:
        load_file(bad)
    hmd = tmp_path / "hmd.toml"
    hmd.write_text(default_config_path().read_text().replace("ipd_m = 0.064", "ipd_m = -1"))
    line = next(i for i, s in enumerate(hmd.read_text().splitlines(), 1) if s.startswith("ipd_m = -1"))
    with pytest.raises(HmdConfigError) as h:
        load_hmd_config(hmd)
    with pytest.raises(SceneError) as s:
        parse_scene("[[spheres]]\nradius = 1\nradiuss = 2\n", "scene.toml")
    for err, where in (
        (c.value, f"{bad}:2: render.mode: "),
        (h.value, f"{hmd}:{line}: eye.ipd_m: "),
        (s.value, "scene.toml:3: spheres[0].radiuss: "),
    ):
        assert isinstance(err, TomlError) and str(err).startswith(where), str(err)


def test_syntax_and_missing_files_name_the_file(tmp_path: Path) -> None:
    p = tmp_path / "x.toml"
    p.write_text("a = 1\n[b\n")
    with pytest.raises(TomlError, match=r"x\.toml:2: TOML syntax error"):
        read_toml(p)
    with pytest.raises(TomlError, match=r"missing\.toml: cannot read"):
        read_toml(tmp_path / "missing.toml")


def test_a_partial_hmd_file_is_checked_but_may_lack_sections(tmp_path: Path) -> None:
    p = tmp_path / "panel.toml"
    p.write_text("[panel]\nrefresh_hz = 90.0\n")
    assert load_hmd_config(p, partial=True) == {"panel": {"refresh_hz": 90.0}}
    with pytest.raises(HmdConfigError, match="missing"):
        load_hmd_config(p)
    p.write_text("[panel]\nrefresh_hz = inf\n")
    with pytest.raises(HmdConfigError, match=r"panel\.refresh_hz: must be a finite number > 0"):
        load_hmd_config(p, partial=True)
