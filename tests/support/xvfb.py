"""Xvfb for the window tests: a private X server per test session (GLX through Mesa llvmpipe).

Without Xvfb the window tests skip, and say so on the terminal; with CI set they fail instead
(.ci/run installs the Debian package xvfb, so a missing Xvfb there is a setup fault, not a pass).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from typing import NoReturn, ParamSpec, Protocol, TypeVar

import pytest

_P = ParamSpec("_P")
_T = TypeVar("_T")


class FreshThread(Protocol):
    """The ``fresh_thread`` fixture: ``fn(*args, **kwargs)`` on a new thread, its result or its error."""

    def __call__(self, fn: Callable[_P, _T], /, *args: _P.args, **kwargs: _P.kwargs) -> _T: ...


def _say(msg: str) -> None:
    # Bypasses pytest's capture on purpose: a skipped window test must be visible in the CI log.
    print(f"\n[tests] {msg}", file=sys.__stderr__, flush=True)


def _die_with_parent() -> None:
    """In the Xvfb child: SIGTERM when pytest dies, even if it dies without running teardown (a GL
    driver abort), so no X server is left behind."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _missing(reason: str) -> NoReturn:
    """Skip, and say so on the terminal; with the environment variable CI set, fail instead: CI installs
    Xvfb (.ci/run), so its absence there is a setup fault, not a pass."""
    if os.environ.get("CI"):
        pytest.fail(reason + " -- CI is set: this is a CI setup fault")
    _say(reason)
    pytest.skip(reason)


@contextlib.contextmanager
def _xvfb(screen: str) -> Iterator[str]:
    """A private Xvfb with one screen of ``screen`` ("WxHxD"); yields ':N' (skips when Xvfb is missing)."""
    exe = shutil.which("Xvfb")
    if exe is None:
        reason = "Xvfb not installed (Debian: apt-get install -y xvfb): window presentation tests skipped"
        _missing(reason)
    r, w = os.pipe()
    proc = subprocess.Popen(
        [exe, "-displayfd", str(w), "-screen", "0", screen, "-nolisten", "tcp", "-noreset"],
        pass_fds=(w,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        preexec_fn=_die_with_parent,
    )
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()  # Xvfb writes the display number it picked, once it is ready
    if not number:
        err = proc.stderr.read().decode(errors="replace")[-500:] if proc.stderr else ""
        proc.kill()
        _missing(f"Xvfb did not start: {err}")
    try:
        yield f":{number}"
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="session")
def xvfb_display() -> Iterator[str]:
    """A ':N' display string of a private Xvfb (2048 x 2048 x 24: room for a 1080 x 1920 portrait window)."""
    with _xvfb("2048x2048x24") as display:
        yield display


@pytest.fixture
def dk2_screen_env(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """$DISPLAY on a private Xvfb whose only monitor has the DK2's portrait mode, 1080 x 1920."""
    with _xvfb("1080x1920x24") as display:
        monkeypatch.setenv("DISPLAY", display)
        monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
        yield display


@pytest.fixture
def x_env(xvfb_display: str, monkeypatch: pytest.MonkeyPatch) -> str:
    """$DISPLAY pointed at the private Xvfb for one test (and no Wayland)."""
    monkeypatch.setenv("DISPLAY", xvfb_display)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    return xvfb_display


@pytest.fixture
def fresh_thread() -> FreshThread:
    """``fresh_thread(fn, *args)``: run fn on a new thread and return its result (re-raising its error).

    A window's GLX context cannot be made current on a thread that holds an EGL context (libglvnd: one
    client API per thread), and the session's ``gl_ctx`` fixture leaves one current on the main thread.
    The daemon presents from its own frame thread for the same reason.
    """

    def run(fn: Callable[_P, _T], /, *args: _P.args, **kwargs: _P.kwargs) -> _T:
        results: list[_T] = []
        errors: list[BaseException] = []

        def target() -> None:
            try:
                results.append(fn(*args, **kwargs))
            except BaseException as exc:
                errors.append(exc)

        t = threading.Thread(target=target, name="present-test")
        t.start()
        t.join()
        if errors:
            raise errors[0]
        return results[0]

    return run
