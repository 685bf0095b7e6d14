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


def _pytest(path: Path, repo_root: Path, **carry: str) -> subprocess.CompletedProcess[str]:
    """pytest with the plugin on ``path``; the environment less make test's carry variables (this may
    run under make test), plus ``carry``."""
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("RIFTD_SKIPS_")} | carry
    argv = [sys.executable, "-m", "pytest", "-p", "tests.support.skip_summary", "-p", "no:cacheprovider"]
    return subprocess.run(
        [*argv, str(path)], cwd=repo_root, capture_output=True, text=True, timeout=120, env=env
    )


def test_the_line_is_the_last_thing_pytest_prints(tmp_path: Path, repo_root: Path) -> None:
    t = tmp_path / "test_some.py"
    t.write_text(
        "import pytest\n"
        f"@pytest.mark.parametrize('i', range(2))\ndef test_x(i):\n    pytest.skip({XVFB!r})\n"
        "def test_y():\n    pass\n"
    )
    res = _pytest(t, repo_root)
    lines = res.stdout.strip().splitlines()
    assert res.returncode == 0, res.stdout + res.stderr
    assert (
        lines[-1]
        == "make test: skipped 2: 2 need xvfb (apt-get install -y xvfb). `.ci/run` installs xvfb and runs make test"
    )
    assert "1 passed, 2 skipped" in lines[-2]


def test_two_runs_carry_their_skips_into_one_line(tmp_path: Path, repo_root: Path) -> None:
    """make test's two runs: the first quiet, the second's line counts both runs' skips."""

    a, b = tmp_path / "test_a.py", tmp_path / "test_b.py"
    a.write_text(f"import pytest\ndef test_x():\n    pytest.skip({XVFB!r})\n")
    b.write_text(
        "import pytest\ndef test_y():\n    pytest.skip('tshark (Wireshark) not installed "
        "(Debian: apt-get install -y tshark)')\n"
    )
    carry = tmp_path / "skips.txt"
    outs = []
    for path, quiet in ((a, "1"), (b, "0")):
        res = _pytest(path, repo_root, RIFTD_SKIPS_FILE=str(carry), RIFTD_SKIPS_QUIET=quiet)
        assert res.returncode == 0, res.stdout + res.stderr
        outs.append(res.stdout.strip().splitlines())
    assert not any(line.startswith("make test:") for line in outs[0])
    assert outs[1][-1] == (
        "make test: skipped 2: 1 need xvfb (apt-get install -y xvfb); 1 need tshark (apt-get install -y "
        "tshark). `.ci/run` installs xvfb and tshark and runs make test"
    )
