"""Every benchmark that writes a report folder defaults to one under reports/, as the README says."""

from __future__ import annotations

from riftd.cli.commands.bench import BENCHES
from riftd.cli.main import build_parser


def test_report_folders_default_under_reports() -> None:
    outs = {}
    for name in BENCHES:
        out = getattr(build_parser().parse_args(["bench", name]), "out", None)
        if isinstance(out, str) and out != "-":
            outs[name] = out
    assert outs["latency"] == "reports/bench-latency"
    assert {n: o for n, o in outs.items() if not o.startswith("reports/")} == {}
