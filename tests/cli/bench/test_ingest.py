"""`riftd bench ingest` runs and reports consistent figures (no timing asserts: speed is the bench's job)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from riftd.cli.main import main


def test_bench_ingest_on_the_demo_capture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ingest.json"
    rc = main(
        ["bench", "ingest", str(_demo()), "--repeat", "1", "--scalar-reports", "300", "--json", str(out)]
    )
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["reports"] == 10000 and r["samples"] == 10000 and r["scalar_reports_timed"] == 300
    for k in (
        "vectorized_samples_per_s",
        "end_to_end_samples_per_s",
        "scalar_samples_per_s",
        "read_reports_per_s",
    ):
        assert r[k] > 0
    assert "samples/s" in capsys.readouterr().out


def _demo() -> Path:
    from riftd.core.paths import bundled_capture

    return bundled_capture()
