"""Hostile riftd.toml files: wrong types, unknown keys and sections, huge and non-finite values,
oversize files and FIFOs. Each is refused with one ``file:line: key: reason`` line (ConfigError),
before anything starts, in bounded time: the file is read under the safe-file rule."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from riftd.core.errors import ConfigError
from riftd.daemon.config import CONFIG_MAX_BYTES, MAX_STRING, Config

NO_USER_FILE = Path("/nonexistent/riftd.toml")

CASES = {
    "wrong-type": ("[render]\nmode = 3\n", ":2: render.mode: expected a string, one of"),
    "wrong-bool": ('[render]\nenabled = "yes"\n', ":2: render.enabled: expected true or false"),
    "table-for-value": ("[render.mode]\nx = 1\n", ":1: render.mode: expected a string"),
    "unknown-key": ('[render]\n\nmoed = "full"\n', ":3: render.moed: unknown key (known in [render]:"),
    "unknown-section": ('[rendr]\nmode = "full"\n', ":1: rendr: unknown section (known:"),
    "huge-int": (
        "[render]\nring_frames = 99999999999999999999\n",
        ":2: render.ring_frames: a 20-digit number",
    ),
    "huge-float": ("[render]\nhang_s = 1e308\n", ":2: render.hang_s: 1e+308 is out of range"),
    "infinity": ("[render]\nhang_s = inf\n", ":2: render.hang_s: inf is out of range"),
    "nan": ("[render]\nhang_s = nan\n", ":2: render.hang_s: nan is out of range"),
    "negative": ("[server]\nmax_batch = -1\n", ":2: server.max_batch: -1 is out of range [1, 4096]"),
    "long-string": (
        '[render]\nscene = "' + "x" * (MAX_STRING + 1) + '"\n',
        f":2: render.scene: a string of {MAX_STRING + 1} characters, over the limit",
    ),
    "duplicate": ('[render]\nmode = "full"\nmode = "full"\n', ":3: TOML syntax error"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_hostile_config_values_name_file_line_and_key(tmp_path: Path, case: str) -> None:
    text, expect = CASES[case]
    path = tmp_path / "riftd.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        Config.load(path, user_file=NO_USER_FILE)
    message = str(info.value)
    assert message.startswith(str(path)) and expect in message, message
    assert "\n" not in message


def test_oversize_fifo_and_device_configs_are_refused_without_reading_them(tmp_path: Path) -> None:
    big = tmp_path / "big.toml"
    with open(big, "wb") as f:
        f.truncate(CONFIG_MAX_BYTES + 1)  # sparse: no disk used
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # would block a plain open() forever
    for path, expect in [(big, "over the limit"), (fifo, "a FIFO"), (Path("/dev/zero"), "character device")]:
        with pytest.raises(ConfigError, match=expect) as info:
            Config.load(path, user_file=NO_USER_FILE)
        assert str(path) in str(info.value)
