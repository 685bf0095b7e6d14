"""The tracking threads' priority requests, each branch of the choice against a fake kernel and a fake
RealtimeKit that return and raise what the real calls do; the render process's policy for real, in a
child process (lowering a priority needs no privilege)."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import threading

import pytest

from riftd.daemon import rtkit
from riftd.daemon.priority import (
    COMPANION_RT_PRIORITY,
    RT_BUDGET_US,
    RT_PRIORITY,
    RT_SOFT_US,
    ThreadPriorities,
    probe_threads,
    render_policy,
)
from riftd.daemon.rtkit import RealtimeKit, RtkitRefused, RtkitUnavailable
from tests.support.priority_fakes import FakeKernel, FakeRtkit, calls_for


def test_root_gets_sched_fifo_within_a_bounded_rt_budget() -> None:
    k = FakeKernel(euid=0)
    tid = k.spawn(101)
    got = ThreadPriorities("auto", calls_for(k, None)).raise_thread("reader", tid)
    assert got.startswith(f"SCHED_FIFO {RT_PRIORITY}") and "RLIMIT_RTTIME 200 ms" in got
    assert k.threads[tid] == (os.SCHED_FIFO, RT_PRIORITY)
    assert k.limits[resource.RLIMIT_RTTIME] == (RT_SOFT_US, RT_BUDGET_US)  # set before the request


def test_rlimit_rtprio_gives_sched_fifo_at_the_priority_it_allows() -> None:
    k = FakeKernel(rtprio=5)  # systemd's LimitRTPRIO=5, say
    tid = k.spawn(7)
    got = ThreadPriorities("auto", calls_for(k, None)).raise_thread("server", tid)
    assert got.startswith("SCHED_FIFO 5") and k.threads[tid] == (os.SCHED_FIFO, 5)


def test_a_desktop_user_gets_sched_rr_from_realtimekit() -> None:
    k = FakeKernel()
    tid = k.spawn(8)
    p = ThreadPriorities("auto", calls_for(k, FakeRtkit(k)))
    got = p.raise_thread("reader", tid)
    assert got == f"SCHED_RR {RT_PRIORITY} via RealtimeKit (RLIMIT_RTTIME 200 ms)"
    assert k.threads[tid] == (os.SCHED_RR, RT_PRIORITY)
    assert p.obtained == {"reader": got}


def test_realtimekit_with_a_smaller_budget_is_given_that_budget_first() -> None:
    k = FakeKernel()
    tid = k.spawn(8)
    kit = FakeRtkit(k)
    kit.props["RTTimeUSecMax"] = ("x", 50_000)

    def strict(interface: str, method: str, signature: str, args: tuple[object, ...]) -> tuple[object, ...]:
        if method == "MakeThreadRealtime" and k.limits[resource.RLIMIT_RTTIME][1] > 50_000:
            raise RtkitRefused(FakeRtkit.DENIED, "Operation not permitted")
        return kit(interface, method, signature, args)

    calls = calls_for(k, kit)
    calls.rtkit = lambda: RealtimeKit(strict)
    got = ThreadPriorities("auto", calls).raise_thread("reader", tid)
    assert "via RealtimeKit (RLIMIT_RTTIME 50 ms)" in got
    assert k.limits[resource.RLIMIT_RTTIME] == (50_000, 50_000)


def test_without_realtime_a_raised_rlimit_nice_gives_nice_minus_5() -> None:
    k = FakeKernel(nice_limit=25)  # LimitNICE=-5
    tid = k.spawn(9)
    got = ThreadPriorities("auto", calls_for(k, None)).raise_thread("reader", tid)
    assert got == "nice -5" and k.nice[tid] == -5 and k.threads[tid] == (os.SCHED_OTHER, 0)


def test_refused_everywhere_it_keeps_the_default_and_says_why() -> None:
    k = FakeKernel()
    tid = k.spawn(10)
    got = ThreadPriorities("auto", calls_for(k, None)).raise_thread("reader", tid)
    assert got.startswith("default priority (")
    assert "SCHED_FIFO refused (EPERM; RLIMIT_RTPRIO 0)" in got
    assert "RealtimeKit: no system D-Bus" in got and "nice -5 refused (EACCES; RLIMIT_NICE 0)" in got
    assert k.threads[tid] == (os.SCHED_OTHER, 0) and k.nice[tid] == 0


def test_realtimekit_high_priority_when_its_real_time_is_refused() -> None:
    k = FakeKernel()
    tid = k.spawn(11)
    kit = FakeRtkit(k)
    kit.props["MaxRealtimePriority"] = ("i", 0)  # rtkit configured to refuse real time (any priority >= 1)
    got = ThreadPriorities("auto", calls_for(k, kit)).raise_thread("reader", tid)
    assert got == "nice -5 via RealtimeKit" and k.nice[tid] == -5


def test_no_real_time_is_asked_when_the_rt_budget_cannot_be_set() -> None:
    k = FakeKernel(euid=0)
    tid = k.spawn(12)

    def refuse(res: int, limits: tuple[int, int]) -> None:
        raise ValueError("not allowed to raise maximum limit")

    calls = calls_for(k, None)
    calls.setrlimit = refuse
    got = ThreadPriorities("auto", calls).raise_thread("reader", tid)
    assert got == "nice -5" and k.threads[tid] == (os.SCHED_OTHER, 0)
    assert "sched_setscheduler" not in k.calls


def test_demote_returns_real_time_threads_to_the_default_policy() -> None:
    k = FakeKernel(euid=0)
    reader, server = k.spawn(20), k.spawn(21)
    p = ThreadPriorities("auto", calls_for(k, None))
    p.raise_thread("reader", reader)
    p.raise_thread("server", server)
    del k.threads[server]  # that thread has ended: ESRCH
    assert sorted(p.demote("exceeded the real-time budget, SIGXCPU")) == ["reader", "server"]
    assert k.threads[reader] == (os.SCHED_OTHER, 0)
    assert p.obtained["reader"] == "default priority (demoted: exceeded the real-time budget, SIGXCPU)"
    assert p.obtained["server"] == "ended (ESRCH)"


@pytest.mark.parametrize("who", ["root", "desktop"])
def test_a_companion_thread_gets_real_time_under_the_tracking_threads(who: str) -> None:
    """The frame thread holds the interpreter the tracking threads wait for: above every ordinary
    program (so none preempts it while it holds the lock), under the reader and the server."""
    k = FakeKernel(euid=0 if who == "root" else 1000)
    reader, frames = k.spawn(40), k.spawn(41)
    p = ThreadPriorities("auto", calls_for(k, None if who == "root" else FakeRtkit(k)))
    p.raise_thread("reader", reader)
    got = p.raise_thread("frames", frames, companion=True)
    policy = os.SCHED_FIFO if who == "root" else os.SCHED_RR
    assert k.threads[frames] == (policy, COMPANION_RT_PRIORITY)
    assert k.threads[reader] == (policy, RT_PRIORITY) and COMPANION_RT_PRIORITY < RT_PRIORITY
    assert got.startswith(("SCHED_FIFO 1 ", "SCHED_RR 1 ")) and p.obtained["frames"] == got
    assert sorted(p.demote("exceeded the real-time budget, SIGXCPU")) == ["frames", "reader"]
    assert k.threads[frames] == (os.SCHED_OTHER, 0)


def test_a_companion_without_real_time_gets_the_same_nice_as_the_tracking_threads() -> None:
    k = FakeKernel(nice_limit=25)
    tid = k.spawn(42)
    got = ThreadPriorities("auto", calls_for(k, None)).raise_thread("frames", tid, companion=True)
    assert got == "nice -5" and k.nice[tid] == -5


def test_off_asks_nothing() -> None:
    k = FakeKernel(euid=0)
    tid = k.spawn(30)
    got = ThreadPriorities("off", calls_for(k, None)).raise_thread("reader", tid)
    assert "server.thread_priority = off" in got and k.calls == []


def test_raise_current_uses_the_calling_threads_native_id() -> None:
    k = FakeKernel(euid=0)
    k.spawn(threading.get_native_id())
    got = ThreadPriorities("auto", calls_for(k, None)).raise_current("reader")
    assert got.startswith("SCHED_FIFO") and k.threads[threading.get_native_id()][0] == os.SCHED_FIFO


@pytest.mark.parametrize(
    ("kernel", "rtkit_there", "expect"),
    [
        (FakeKernel(euid=0), False, "SCHED_FIFO 10 (running as root)"),
        (FakeKernel(rtprio=99), False, "SCHED_FIFO 10 (RLIMIT_RTPRIO 99)"),
        (FakeKernel(), True, "SCHED_RR 10 via RealtimeKit"),
        (FakeKernel(nice_limit=25), False, "nice -5 (RLIMIT_NICE 25)"),
        (FakeKernel(), False, "default priority (RealtimeKit: no system D-Bus"),
    ],
)
def test_doctor_probe_says_what_each_machine_gives_without_changing_it(
    kernel: FakeKernel, rtkit_there: bool, expect: str
) -> None:
    got = probe_threads(calls_for(kernel, FakeRtkit(kernel) if rtkit_there else None))
    assert got.startswith(expect)
    assert "sched_setscheduler" not in kernel.calls and "setpriority" not in kernel.calls


def test_realtimekit_wrapper_reads_variants_and_refuses_a_bad_reply() -> None:
    kit = RealtimeKit(lambda i, m, s, a: (("i", 20),))
    assert kit.max_realtime_priority() == 20
    bad = RealtimeKit(lambda i, m, s, a: (("s", "twenty"),))
    with pytest.raises(RtkitRefused, match="not an integer"):
        bad.max_realtime_priority()


def test_realtimekit_without_a_system_bus_is_unavailable(
    monkeypatch: pytest.MonkeyPatch, tmp_path: object
) -> None:
    monkeypatch.setenv("DBUS_SYSTEM_BUS_ADDRESS", f"unix:path={tmp_path}/no-bus")
    with pytest.raises(RtkitUnavailable):  # "no system D-Bus (...)", or jeepney not installed
        rtkit.connect(timeout_s=0.5)


def test_auto_is_sched_batch_and_the_render_process_gets_it() -> None:
    """For real, in a child (the test process keeps its own priority): auto gives SCHED_BATCH and nice."""
    assert render_policy("auto") == "SCHED_BATCH" and render_policy("idle") == "SCHED_IDLE"
    code = (
        "import os; from riftd.daemon.priority import apply_render_priority as a; "
        "r = a(5, 'auto', 'auto'); print(r['sched'], os.sched_getscheduler(0) == os.SCHED_BATCH, "
        "os.getpriority(os.PRIO_PROCESS, 0))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    sched, batch, nice = out.stdout.split()
    assert sched == "SCHED_BATCH" and batch == "True" and int(nice) == os.getpriority(os.PRIO_PROCESS, 0) + 5
