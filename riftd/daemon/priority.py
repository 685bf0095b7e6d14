"""CPU priorities: tracking and the socket API first, rendering a fair share, other programs theirs.

On a machine without a GPU, llvmpipe renders on the same cores that read the headset and answer
clients, and other programs run there too; a frame can wait, a sample read late can be lost and a pose
answered late is stale. So:

- the render process lowers itself: ``nice`` (``render.nice``) and a scheduling policy
  (``render.sched``, sched(7)): ``auto`` is SCHED_BATCH where the kernel has it (a fair share against
  other programs at that niceness, never preempting a waking thread), SCHED_OTHER otherwise;
  ``idle`` (SCHED_IDLE) gets only CPU that nothing else wants, so any CPU-bound program starves it;
- llvmpipe's rasteriser threads are limited (``LP_NUM_THREADS``, Mesa's llvmpipe documentation) to
  leave one core free, unless the user set the variable;
- the sensor reader and the API server threads ask for real-time priority (:class:`ThreadPriorities`,
  ``server.thread_priority``), first within a bounded RT budget (RLIMIT_RTTIME), in this order:
  SCHED_FIFO directly (root, CAP_SYS_NICE, or an RLIMIT_RTPRIO such as systemd's ``LimitRTPRIO=``),
  RealtimeKit's SCHED_RR over D-Bus (a desktop's way, :mod:`riftd.daemon.rtkit`), then a negative nice
  value (CAP_SYS_NICE or an RLIMIT_NICE such as ``LimitNICE=``), RealtimeKit's high priority; refused
  everywhere, they keep the default and say why;
- the daemon's other Python threads that run while tracking does (the frame loop) ask the same way at
  the lowest real-time priority (``COMPANION_RT_PRIORITY``), under the tracking threads: CPython runs one
  thread at a time (the GIL), so a real-time thread waiting for the interpreter waits for its holder,
  and a holder at normal priority can be preempted by any other program while it holds it (priority
  inversion: the server then answers late however high its own priority). A companion holds the lock
  only for short steps and blocks between them; the PNG writer, which can hold a CPU for longer than the
  RT budget, keeps the default.

Every function returns what it applied, so ``riftd doctor``, ``status`` and the render process's ready
message can say so. The system calls are injected (:class:`SysCalls`) so that each branch is tested
with what the real calls return and raise.
"""

from __future__ import annotations

import errno
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from riftd.daemon.rtkit import RealtimeKit, RtkitRefused, RtkitUnavailable

SCHED_POLICIES = {"auto": "SCHED_BATCH", "batch": "SCHED_BATCH", "idle": "SCHED_IDLE", "other": "SCHED_OTHER"}
READER_NICE = -5  # the tracking threads' niceness, where real-time priority is refused
#: SCHED_FIFO priority of the reader and server threads: under RealtimeKit's default
#: MaxRealtimePriority (20), and far under the kernel's own threads (sched(7): 1..99).
RT_PRIORITY = 10
#: SCHED_FIFO priority of the companion threads: above every ordinary program, under the tracking threads.
COMPANION_RT_PRIORITY = 1
#: RLIMIT_RTTIME (setrlimit(2)): CPU time in microseconds a real-time thread may use without a
#: blocking system call. At the soft limit the kernel sends SIGXCPU (the threads are then demoted,
#: ``ThreadPriorities.demote``); at the hard limit SIGKILL. The hard limit is RealtimeKit's default
#: RTTimeUSecMax, which it requires at most.
RT_BUDGET_US = 200_000
RT_SOFT_US = 100_000

_INF = -1  # resource.RLIM_INFINITY on Linux


def _errname(exc: OSError) -> str:
    code = exc.errno
    return errno.errorcode.get(code, str(code)) if code is not None else type(exc).__name__


@dataclass
class SysCalls:
    """The system calls the priority requests make; the defaults are the real ones (os, resource and
    RealtimeKit over D-Bus). Tests replace each with a fake that returns and raises as the real one."""

    sched_setscheduler: Callable[[int, int, os.sched_param], None]
    setpriority: Callable[[int, int, int], None]
    getrlimit: Callable[[int], tuple[int, int]]
    setrlimit: Callable[[int, tuple[int, int]], None]
    geteuid: Callable[[], int]
    rtkit: Callable[[], RealtimeKit]

    @classmethod
    def real(cls) -> SysCalls:
        import resource

        from riftd.daemon import rtkit

        return cls(
            sched_setscheduler=os.sched_setscheduler,
            setpriority=os.setpriority,
            getrlimit=resource.getrlimit,
            setrlimit=resource.setrlimit,
            geteuid=os.geteuid,
            rtkit=rtkit.connect,
        )


def _limits() -> tuple[int, int, int] | None:
    """(RLIMIT_RTTIME, RLIMIT_RTPRIO, RLIMIT_NICE) where the platform has them (Linux), else None."""
    import resource

    names = ("RLIMIT_RTTIME", "RLIMIT_RTPRIO", "RLIMIT_NICE")
    if not all(hasattr(resource, n) for n in names) or not hasattr(os, "SCHED_FIFO"):
        return None
    return resource.RLIMIT_RTTIME, resource.RLIMIT_RTPRIO, resource.RLIMIT_NICE


def render_policy(sched: str) -> str:
    """The policy ``render.sched`` names on this kernel: ``auto`` is SCHED_BATCH, else SCHED_OTHER."""
    name = SCHED_POLICIES[sched]
    if sched == "auto" and not hasattr(os, name):
        return "SCHED_OTHER"
    return name


def lp_num_threads(setting: str | int, cpus: int | None = None) -> int:
    """llvmpipe threads for ``render.lp_threads``: "auto" leaves one core (at least 1 thread)."""
    if setting == "auto":
        n = cpus if cpus is not None else (os.cpu_count() or 1)
        return max(1, n - 1)
    return int(setting)


def apply_render_priority(nice: int, sched: str, lp_threads: str | int) -> dict[str, Any]:
    """Called first thing in the render process (before any GL library loads). Returns what applied."""
    applied: dict[str, Any] = {}
    try:
        applied["nice"] = os.nice(int(nice))
    except OSError as exc:
        applied["nice"] = f"refused: {exc.strerror}"
    policy_name = render_policy(sched)
    policy = getattr(os, policy_name, None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        applied["sched"] = f"{policy_name} not available on this system"
    else:
        try:
            os.sched_setscheduler(0, policy, os.sched_param(0))
            applied["sched"] = policy_name
        except OSError as exc:
            applied["sched"] = f"{policy_name} refused: {exc.strerror}"
    user = os.environ.get("LP_NUM_THREADS")
    if user is not None:
        applied["lp_num_threads"] = f"{user} (set by the user)"
    else:
        n = lp_num_threads(lp_threads)
        os.environ["LP_NUM_THREADS"] = str(n)
        applied["lp_num_threads"] = n
    return applied


class ThreadPriorities:
    """Raises the priority of the daemon's tracking threads (the reader, the API server), one call per
    thread, and remembers what each got (``obtained``, for ``status``).

    ``mode``: ``server.thread_priority``: ``auto`` asks as the module docstring says, ``off`` asks
    nothing. Real time is only asked within the RT budget: RLIMIT_RTTIME is lowered first (lowering a
    limit needs no privilege), and a refused setrlimit means no real-time request at all.
    """

    def __init__(
        self,
        mode: str = "auto",
        calls: SysCalls | None = None,
        *,
        rt_priority: int = RT_PRIORITY,
        nice: int = READER_NICE,
        budget_us: int = RT_BUDGET_US,
    ):
        self.mode = mode
        self._sys = calls if calls is not None else SysCalls.real()
        self.rt_priority, self.nice, self.budget_us = int(rt_priority), int(nice), int(budget_us)
        self.obtained: dict[str, str] = {}
        self._realtime: dict[str, int] = {}  # thread name -> TID, of the threads in a real-time policy
        self._budget: int | None = None  # the RLIMIT_RTTIME hard limit set, in us
        self._kit: RealtimeKit | None = None
        self._kit_error: str | None = None
        self._lock = threading.Lock()

    def raise_current(self, name: str, *, companion: bool = False) -> str:
        """``raise_thread`` for the calling thread."""
        return self.raise_thread(name, threading.get_native_id(), companion=companion)

    def raise_thread(self, name: str, tid: int, *, companion: bool = False) -> str:
        """Ask for the best priority this machine gives thread ``tid``; returns (and keeps) what it got.
        ``companion``: at ``COMPANION_RT_PRIORITY``, under the tracking threads (module docstring)."""
        with self._lock:
            if self.mode == "off":
                got = "default priority (server.thread_priority = off)"
            elif _limits() is None:
                got = "default priority (no real-time scheduling on this system)"
            else:
                got = self._raise(name, tid, COMPANION_RT_PRIORITY if companion else self.rt_priority)
            self.obtained[name] = got
        return got

    def _raise(self, name: str, tid: int, rt_priority: int) -> str:
        tried: list[str] = []
        if self._rt_budget(tried):
            got = self._fifo(name, tid, tried, rt_priority) or self._rtkit_realtime(
                name, tid, tried, rt_priority
            )
            if got:
                return got
        got = self._nice(tid, tried) or self._rtkit_nice(tid, tried)
        return got or "default priority (" + "; ".join(tried) + ")"

    def _rt_budget(self, tried: list[str], most_us: int | None = None) -> bool:
        """Bound the real-time CPU time (RLIMIT_RTTIME) before any real-time request."""
        limits = _limits()
        assert limits is not None
        want = self.budget_us if most_us is None else min(self.budget_us, most_us)
        if self._budget is not None and self._budget <= want:
            return True
        try:
            _soft, hard = self._sys.getrlimit(limits[0])
            hard = want if hard == _INF else min(hard, want)
            self._sys.setrlimit(limits[0], (min(RT_SOFT_US, hard), hard))
        except (OSError, ValueError) as exc:
            tried.append(f"no RT budget: RLIMIT_RTTIME not set ({exc})")
            return False
        self._budget = hard
        return True

    def _budget_text(self) -> str:
        return f"RLIMIT_RTTIME {(self._budget or 0) / 1000:g} ms"

    def _fifo(self, name: str, tid: int, tried: list[str], rt_priority: int) -> str | None:
        limits = _limits()
        assert limits is not None
        rtprio = self._sys.getrlimit(limits[1])[0]
        prio = rt_priority
        if self._sys.geteuid() != 0 and rtprio != _INF and 0 < rtprio < prio:
            prio = rtprio  # the most RLIMIT_RTPRIO allows
        try:
            self._sys.sched_setscheduler(tid, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(prio))
        except OSError as exc:
            limit = "unlimited" if rtprio == _INF else str(rtprio)
            tried.append(f"SCHED_FIFO refused ({_errname(exc)}; RLIMIT_RTPRIO {limit})")
            return None
        self._realtime[name] = tid
        return f"SCHED_FIFO {prio} ({self._budget_text()})"

    def _rtkit(self, tried: list[str]) -> RealtimeKit | None:
        if self._kit is None and self._kit_error is None:
            try:
                self._kit = self._sys.rtkit()
            except RtkitUnavailable as exc:
                self._kit_error = str(exc)
        if self._kit is None:
            tried.append(f"RealtimeKit: {self._kit_error}")
        return self._kit

    def _rtkit_realtime(self, name: str, tid: int, tried: list[str], rt_priority: int) -> str | None:
        kit = self._rtkit(tried)
        if kit is None:
            return None
        try:
            prio = min(rt_priority, kit.max_realtime_priority())
            if prio < 1:
                tried.append(f"RealtimeKit grants no real-time priority (MaxRealtimePriority {prio})")
                return None
            if not self._rt_budget(tried, kit.rttime_usec_max()):  # rtkit refuses a larger hard limit
                return None
            kit.make_thread_realtime(tid, prio)
        except (RtkitRefused, RtkitUnavailable) as exc:
            tried.append(f"RealtimeKit real time refused ({exc})")
            return None
        self._realtime[name] = tid
        return f"SCHED_RR {prio} via RealtimeKit ({self._budget_text()})"

    def _nice(self, tid: int, tried: list[str]) -> str | None:
        limits = _limits()
        assert limits is not None
        try:
            self._sys.setpriority(os.PRIO_PROCESS, tid, self.nice)
        except OSError as exc:
            soft = self._sys.getrlimit(limits[2])[0]
            limit = "unlimited" if soft == _INF else str(soft)
            tried.append(f"nice {self.nice} refused ({_errname(exc)}; RLIMIT_NICE {limit})")
            return None
        return f"nice {self.nice}"

    def _rtkit_nice(self, tid: int, tried: list[str]) -> str | None:
        kit = self._kit  # only asked when it is there (its absence is already in ``tried``)
        if kit is None:
            return None
        try:
            nice = max(self.nice, kit.min_nice_level())
            kit.make_thread_high_priority(tid, nice)
        except (RtkitRefused, RtkitUnavailable) as exc:
            tried.append(f"RealtimeKit high priority refused ({exc})")
            return None
        return f"nice {nice} via RealtimeKit"

    def demote(self, why: str) -> list[str]:
        """Back to SCHED_OTHER for every thread in a real-time policy (on SIGXCPU: one of them used the
        soft RT budget without sleeping). Returns the names demoted."""
        with self._lock:
            names = list(self._realtime)
            for name, tid in self._realtime.items():
                try:
                    self._sys.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                    self.obtained[name] = f"default priority (demoted: {why})"
                except OSError as exc:  # the thread has ended (ESRCH)
                    self.obtained[name] = f"ended ({_errname(exc)})"
            self._realtime.clear()
        return names

    def install_sigxcpu(self, log: Callable[[str], None]) -> bool:
        """Demote the real-time threads on SIGXCPU instead of the default action (kill with a core);
        only from the main thread (where Python runs signal handlers). True when installed."""
        import signal

        if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGXCPU"):
            return False

        def handler(signum: int, frame: object) -> None:
            names = self.demote("exceeded the real-time budget, SIGXCPU")
            log(
                f"a real-time thread used {RT_SOFT_US / 1000:g} ms of CPU without sleeping: "
                f"{', '.join(names) or 'none'} back to default priority"
            )

        signal.signal(signal.SIGXCPU, handler)
        return True

    def close(self) -> None:
        kit, self._kit = self._kit, None
        if kit is not None:
            kit.close()


def probe_threads(calls: SysCalls | None = None) -> str:
    """What the tracking threads would get on this machine, judged without changing a priority (it
    asks RealtimeKit only for its properties): for `riftd doctor`."""
    sys_ = calls if calls is not None else SysCalls.real()
    limits = _limits()
    if limits is None:
        return "default priority (no real-time scheduling on this system)"
    rtprio, nice_lim = sys_.getrlimit(limits[1])[0], sys_.getrlimit(limits[2])[0]
    if sys_.geteuid() == 0:
        return f"SCHED_FIFO {RT_PRIORITY} (running as root), RT budget {RT_BUDGET_US / 1000:g} ms"
    if rtprio == _INF or rtprio > 0:
        prio = RT_PRIORITY if rtprio == _INF else min(RT_PRIORITY, rtprio)
        return f"SCHED_FIFO {prio} (RLIMIT_RTPRIO {'unlimited' if rtprio == _INF else rtprio})"
    try:
        kit = sys_.rtkit()
        try:
            prio = min(RT_PRIORITY, kit.max_realtime_priority())
            if prio >= 1:
                return f"SCHED_RR {prio} via RealtimeKit (RTTimeUSecMax {kit.rttime_usec_max()} us)"
            rtkit_text = f"RealtimeKit grants no real-time priority (MaxRealtimePriority {prio})"
        finally:
            kit.close()
    except (RtkitUnavailable, RtkitRefused) as exc:
        rtkit_text = f"RealtimeKit: {exc}"
    if nice_lim == _INF or nice_lim >= 20 - READER_NICE:
        return f"nice {READER_NICE} (RLIMIT_NICE {nice_lim}); {rtkit_text}"
    return (
        f"default priority ({rtkit_text}; RLIMIT_RTPRIO 0 and RLIMIT_NICE {nice_lim}: raise them with "
        "LimitRTPRIO= / LimitNICE= in the systemd unit, or install rtkit)"
    )


def probe(nice: int, sched: str, lp_threads: str | int, calls: SysCalls | None = None) -> dict[str, Any]:
    """What `riftd doctor` reports: what the render process and the tracking threads would get on
    this machine, judged without changing anything (lowering a priority is always allowed)."""
    policy = render_policy(sched)
    user = os.environ.get("LP_NUM_THREADS")
    return {
        "cpus": os.cpu_count(),
        "render_nice": int(nice),
        "render_sched": policy
        if hasattr(os, policy) and hasattr(os, "sched_setscheduler")
        else "not available",
        "lp_num_threads": f"{user} (set by the user)" if user is not None else lp_num_threads(lp_threads),
        "reader_thread": probe_threads(calls),
    }
