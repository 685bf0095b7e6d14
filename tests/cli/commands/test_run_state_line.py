"""`riftd run`'s state line: what it says as the link state changes, before and after a first connect."""

from __future__ import annotations

import pytest

from riftd.cli.commands.run import _StateLine


class _States:
    def __init__(self, states: list[str]):
        self.states = states

    def state(self) -> str:
        return self.states.pop(0)


def _lines(states: list[str], capsys: pytest.CaptureFixture[str]) -> list[str]:
    line = _StateLine(_States(list(states)))
    for _ in states:
        line()
    return capsys.readouterr().err.splitlines()


def test_no_headset_ever_is_not_called_disconnected(capsys: pytest.CaptureFixture[str]) -> None:
    lines = _lines(["disconnected", "reconnecting", "disconnected", "reconnecting"], capsys)
    assert lines == ["riftd run: headset not connected yet; waiting for it"]


def test_after_a_connect_every_change_is_said(capsys: pytest.CaptureFixture[str]) -> None:
    lines = _lines(
        ["reconnecting", "starting", "connected", "connected", "disconnected", "reconnecting"], capsys
    )
    assert lines == [
        "riftd run: headset not connected yet; waiting for it",
        "riftd run: headset starting",
        "riftd run: headset connected",
        "riftd run: headset disconnected",
        "riftd run: headset reconnecting",
    ]
