"""A pytest plugin for ``make test``: one line at the very end saying what was skipped, why, and how to
install what was missing (the skip reasons name the package: "Xvfb not installed (Debian: apt-get
install -y xvfb)..."). ``make test`` loads it with ``-p tests.support.skip_summary``.

Skip reasons that differ only in a path or a number (one per parametrised case) count as one reason.

``make test`` runs pytest twice (the tests in parallel, then those marked realtime alone): with
``RIFTD_SKIPS_FILE`` set, each run adds its skip reasons to that file and the line counts them all;
``RIFTD_SKIPS_QUIET=1`` (the first run) prints nothing.
"""

from __future__ import annotations

import os
import re
from collections import Counter
from collections.abc import Iterable

import pytest

#: the Debian packages `.ci/run` installs when missing
CI_INSTALLS = ("xvfb", "tshark")
_KEY = pytest.StashKey[str]()
_INSTALL = re.compile(r"(apt-get install -y|pip install) ([\w.+-]+)")


def _reason(report: pytest.TestReport) -> str:
    longrepr = report.longrepr
    text = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
    return text.removeprefix("Skipped: ").strip() or "no reason given"


def _group(reason: str) -> tuple[str, str]:
    """(key, text): skips that name one package to install are one group, whatever else they say;
    other reasons are grouped with what varies per case (quoted values, numbers) folded."""
    m = _INSTALL.search(reason)
    if m:
        return f"{m.group(1)} {m.group(2)}", f"need {m.group(2)} ({m.group(1)} {m.group(2)})"
    return re.sub(r"\d+", "N", re.sub(r"'[^']*'|\"[^\"]*\"", "...", reason)), reason


def summary_line(reasons: Iterable[str]) -> str | None:
    """``make test: skipped N: k need PKG (apt-get install -y PKG); ...``; None when nothing was skipped."""
    groups: Counter[str] = Counter()
    text: dict[str, str] = {}
    for r in reasons:
        key, what = _group(r)
        groups[key] += 1
        text.setdefault(key, what)
    if not groups:
        return None
    line = f"make test: skipped {sum(groups.values())}: " + "; ".join(
        f"{n} {text[k]}" for k, n in groups.most_common()
    )
    ci = [pkg for pkg in CI_INSTALLS if f"apt-get install -y {pkg}" in groups]
    if ci:
        line += f". `.ci/run` installs {' and '.join(ci)} and runs make test"
    return line


@pytest.hookimpl(trylast=True)
def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter, config: pytest.Config) -> None:
    reports = terminalreporter.stats.get("skipped", [])
    reasons = [_reason(r) for r in reports if isinstance(r, pytest.TestReport)]
    carry = os.environ.get("RIFTD_SKIPS_FILE")
    if carry and not hasattr(config, "workerinput"):  # the controller's count, not a pytest-xdist worker's
        reasons = _carry(carry, reasons)
    line = summary_line(reasons)
    if line is not None and os.environ.get("RIFTD_SKIPS_QUIET") != "1":
        config.stash[_KEY] = line


def _carry(path: str, reasons: list[str]) -> list[str]:
    """The reasons of the earlier runs (one per line in ``path``) and these, all written back."""
    try:
        with open(path, encoding="utf-8") as f:
            earlier = [r for r in f.read().splitlines() if r]
    except FileNotFoundError:
        earlier = []
    every = earlier + [" ".join(r.split()) for r in reasons]  # one line each
    with open(path, "w", encoding="utf-8") as f:
        f.write("".join(r + "\n" for r in every))
    return every


def pytest_unconfigure(config: pytest.Config) -> None:
    """After pytest's own last line ("N passed, M skipped in ..."), so it is the last thing printed."""
    line = config.stash.get(_KEY, None)
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if line is not None and isinstance(reporter, pytest.TerminalReporter):
        reporter.write_line(line)
