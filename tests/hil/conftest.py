from __future__ import annotations

import json
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


@pytest.fixture
def hil(capsys):
    """Run `riftd hil` in-process; returns (exit code, stdout, stderr, report.json as a dict)."""
    from riftd.cli.main import main

    def run(out: Path, *args: str):
        rc = main(["hil", *args, "--out", str(out), "--force"])
        cap = capsys.readouterr()
        rep_path = out / "report.json"
        rep = json.loads(rep_path.read_text()) if rep_path.exists() else None
        return rc, cap.out, cap.err, rep

    return run
