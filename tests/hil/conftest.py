from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import pytest

from riftd.sim.grbl import GrblSim

HERE = Path(__file__).resolve().parent
#: ``grbl_sim(**options)`` (tests/conftest.py): a started GrblSim, closed after the test.
GrblFactory = Callable[..., GrblSim]
#: `riftd hil` in-process: (exit code, stdout, stderr, report.json or None)
HilResult = tuple[int, str, str, dict[str, Any] | None]


class HilRun(Protocol):
    def __call__(self, out: Path, *args: str, plots: bool = False) -> HilResult: ...


@pytest.fixture
def hil(capsys: pytest.CaptureFixture[str]) -> HilRun:
    """Run `riftd hil` in-process; returns (exit code, stdout, stderr, report.json as a dict). With
    ``--no-plots`` unless ``plots``: matplotlib takes longer than the analysis, and the tests that look
    at the plots ask for them."""
    from riftd.cli.main import main

    def run(out: Path, *args: str, plots: bool = False) -> HilResult:
        rc = main(["hil", *args, "--out", str(out), "--force", *([] if plots else ["--no-plots"])])
        cap = capsys.readouterr()
        rep_path = out / "report.json"
        rep = json.loads(rep_path.read_text()) if rep_path.exists() else None
        return rc, cap.out, cap.err, rep

    return run
