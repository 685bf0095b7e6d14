"""`make test`'s last line: what was skipped, why, and how to install it (tests/support/skip_summary.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.support.skip_summary import summary_line

XVFB = "Xvfb not installed (Debian: apt-get install -y xvfb): window presentation tests skipped"


def test_skips_naming_one_package_are_one_group_with_the_install_command() -> None:
    reasons = [XVFB] * 3 + [
        "tshark (Wireshark) not installed (Debian: apt-get install -y tshark)",
        "editcap (Wireshark) not installed (Debian: apt-get install -y tshark)",
        "BROAD trials not found at /a/b",
    ]
    assert summary_line(reasons) == (
        "make test: skipped 6: 3 need xvfb (apt-get install -y xvfb); 2 need tshark (apt-get install -y "
        "tshark); 1 BROAD trials not found at /a/b. `.ci/run` installs xvfb and tshark and runs make test"
    )
    assert summary_line([]) is None


def test_the_line_is_the_last_thing_pytest_prints(tmp_path: Path, repo_root: Path) -> None:
    t = tmp_path / "test_some.py"
    t.write_text(
        "import pytest\n"
        f"@pytest.mark.parametrize('i', range(2))\ndef test_x(i):\n    pytest.skip({XVFB!r})\n"
        "def test_y():\n    pass\n"
    )
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-p",
            "tests.support.skip_summary",
            "-p",
            "no:cacheprovider",
            str(t),
        ],
        cwd=repo_root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = res.stdout.strip().splitlines()
    assert res.returncode == 0, res.stdout + res.stderr
    assert (
        lines[-1]
        == "make test: skipped 2: 2 need xvfb (apt-get install -y xvfb). `.ci/run` installs xvfb and runs make test"
    )
    assert "1 passed, 2 skipped" in lines[-2]
