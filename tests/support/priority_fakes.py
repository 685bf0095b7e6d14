"""A fake kernel and a fake RealtimeKit for the priority requests (riftd/daemon/priority.py): each
returns and raises what the real calls do."""

from __future__ import annotations

import errno
import os
import resource

from riftd.daemon import rtkit
from riftd.daemon.priority import SysCalls
from riftd.daemon.rtkit import RealtimeKit, RtkitRefused, RtkitUnavailable

INF = resource.RLIM_INFINITY
RT_POLICIES = (os.SCHED_FIFO, os.SCHED_RR)


class FakeKernel:
    """sched_setscheduler(2), setpriority(2) and setrlimit(2) as Linux answers an unprivileged user
    (or root, euid 0), through Python's wrappers:
    - a real-time policy needs root/CAP_SYS_NICE or a priority within RLIMIT_RTPRIO's soft limit,
      else EPERM; a priority outside 1..99 for it (or not 0 for SCHED_OTHER) is EINVAL; an unknown
      TID is ESRCH (ProcessLookupError);
    - a nice value below the current one needs root or 20 - nice <= RLIMIT_NICE, else EACCES;
    - setrlimit raises ValueError for soft > hard and for raising the hard limit without root, as
      Python's resource module does for EINVAL and EPERM."""

    def __init__(self, euid: int = 1000, rtprio: int = 0, nice_limit: int = 0) -> None:
        self.euid = euid
        self.limits = {
            resource.RLIMIT_RTPRIO: (rtprio, rtprio),
            resource.RLIMIT_NICE: (nice_limit, nice_limit),
            resource.RLIMIT_RTTIME: (INF, INF),
        }
        self.threads: dict[int, tuple[int, int]] = {}  # tid -> (policy, priority); nice kept apart
        self.nice: dict[int, int] = {}
        self.calls: list[str] = []

    def spawn(self, tid: int) -> int:
        self.threads[tid] = (os.SCHED_OTHER, 0)
        self.nice[tid] = 0
        return tid

    def sched_setscheduler(self, tid: int, policy: int, param: os.sched_param) -> None:
        self.calls.append("sched_setscheduler")
        if tid not in self.threads:
            raise ProcessLookupError(errno.ESRCH, os.strerror(errno.ESRCH))
        base, prio = policy & ~os.SCHED_RESET_ON_FORK, param.sched_priority
        if (base in RT_POLICIES and not 1 <= prio <= 99) or (base not in RT_POLICIES and prio != 0):
            raise OSError(errno.EINVAL, os.strerror(errno.EINVAL))
        if base in RT_POLICIES and self.euid != 0 and prio > self.limits[resource.RLIMIT_RTPRIO][0]:
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))
        self.threads[tid] = (base, prio)

    def setpriority(self, which: int, tid: int, nice: int) -> None:
        self.calls.append("setpriority")
        if tid not in self.nice:
            raise ProcessLookupError(errno.ESRCH, os.strerror(errno.ESRCH))
        if nice < self.nice[tid] and self.euid != 0 and 20 - nice > self.limits[resource.RLIMIT_NICE][0]:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))
        self.nice[tid] = nice

    def getrlimit(self, res: int) -> tuple[int, int]:
        return self.limits[res]

    def setrlimit(self, res: int, limits: tuple[int, int]) -> None:
        self.calls.append("setrlimit")
        soft, hard = limits
        old_hard = self.limits[res][1]
        if hard != INF and (soft == INF or soft > hard):
            raise ValueError("current limit exceeds maximum limit")
        if self.euid != 0 and old_hard != INF and (hard == INF or hard > old_hard):
            raise ValueError("not allowed to raise maximum limit")
        self.limits[res] = (soft, hard)

    def geteuid(self) -> int:
        return self.euid


class FakeRtkit:
    """RealtimeKit's answers (rtkit.c, default rtkit-daemon settings): MaxRealtimePriority 20,
    MinNiceLevel -15, RTTimeUSecMax 200000; a request past them, or from a process whose
    RLIMIT_RTTIME hard limit is unset or larger, is org.freedesktop.DBus.Error.AccessDenied. A granted
    MakeThreadRealtime sets SCHED_RR | SCHED_RESET_ON_FORK, as rtkit does through its own privilege."""

    DENIED = "org.freedesktop.DBus.Error.AccessDenied"

    def __init__(self, kernel: FakeKernel) -> None:
        self.kernel = kernel
        self.props = {
            "MaxRealtimePriority": ("i", 20),
            "MinNiceLevel": ("i", -15),
            "RTTimeUSecMax": ("x", 200_000),
        }

    def __call__(
        self, interface: str, method: str, signature: str, args: tuple[object, ...]
    ) -> tuple[object, ...]:
        if interface == rtkit.PROPERTIES and method == "Get" and signature == "ss":
            assert args[0] == rtkit.INTERFACE
            return (self.props[str(args[1])],)
        assert interface == rtkit.INTERFACE
        tid, value = args
        assert isinstance(tid, int) and isinstance(value, int)
        hard = self.kernel.limits[resource.RLIMIT_RTTIME][1]
        if method == "MakeThreadRealtime" and signature == "tu":
            if not 1 <= value <= self.props["MaxRealtimePriority"][1] or hard == INF or hard > 200_000:
                raise RtkitRefused(self.DENIED, "Operation not permitted")
            self.kernel.threads[tid] = (os.SCHED_RR, value)
            return ()
        if method == "MakeThreadHighPriority" and signature == "ti":
            if value < -15:
                raise RtkitRefused(self.DENIED, "Operation not permitted")
            self.kernel.nice[tid] = value
            return ()
        raise RtkitRefused("org.freedesktop.DBus.Error.UnknownMethod", method)


def calls_for(kernel: FakeKernel, kit: FakeRtkit | None) -> SysCalls:
    def connect() -> RealtimeKit:
        if kit is None:
            raise RtkitUnavailable("no system D-Bus ([Errno 2] No such file or directory)")
        return RealtimeKit(kit)

    return SysCalls(
        sched_setscheduler=kernel.sched_setscheduler,
        setpriority=kernel.setpriority,
        getrlimit=kernel.getrlimit,
        setrlimit=kernel.setrlimit,
        geteuid=kernel.geteuid,
        rtkit=connect,
    )
