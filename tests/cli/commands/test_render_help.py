"""`riftd render --help` names the bundled scenes as installed, so a new scene file shows up by itself."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from riftd.cli.commands import render
from riftd.cli.main import main


def test_help_lists_every_bundled_scene(repo_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    on_disk = sorted(p.stem for p in (repo_root / "configs" / "scenes").glob("*.toml"))
    assert "mesh_room" in on_disk and render.bundled_scene_names() == on_disk
    with pytest.raises(SystemExit):
        main(["render", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps the help
    m = re.search(r"bundled scene name \(([^)]*)\)", text)
    assert m is not None and m.group(1).split(", ") == on_disk
