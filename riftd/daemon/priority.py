"""CPU priorities: tracking and the socket API first, rendering with what is left.

On a machine without a GPU, llvmpipe renders on the same cores that read the headset and answer
clients; a frame can wait, a sample read late can be lost and a pose answered late is stale. So:

- the render process lowers itself: ``nice`` (``render.nice``) and, where the kernel allows it, the
  SCHED_BATCH (or SCHED_IDLE: only spare CPU) policy (``render.sched``, sched(7));
- llvmpipe's rasteriser threads are limited (``LP_NUM_THREADS``, Mesa's llvmpipe documentation) to
  leave one core free, unless the user set the variable;
- the sensor reader thread asks for a higher priority (a negative nice value for its thread), which
  only a process with CAP_SYS_NICE (or a raised RLIMIT_NICE) gets; refused, it keeps the default.

Every function returns what it applied, so ``riftd doctor`` and the render process's ready message can
say so.
"""

from __future__ import annotations

import os
import threading
from typing import Any

SCHED_POLICIES = {"batch": "SCHED_BATCH", "idle": "SCHED_IDLE", "other": "SCHED_OTHER"}
READER_NICE = -5  # the reader thread's niceness, when permitted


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
    policy_name = SCHED_POLICIES[sched]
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


def boost_current_thread(nice: int = READER_NICE) -> str:
    """Lower the calling thread's niceness (Linux: per-thread via its TID). Returns what happened."""
    get_tid = getattr(threading, "get_native_id", None)
    if get_tid is None or not hasattr(os, "setpriority"):
        return "not supported"
    try:
        os.setpriority(os.PRIO_PROCESS, get_tid(), int(nice))
        return f"nice {nice}"
    except OSError as exc:
        return f"nice {nice} refused ({exc.strerror}): default priority"


def probe(nice: int, sched: str, lp_threads: str | int) -> dict[str, Any]:
    """What `riftd doctor` reports: what the render process and the reader would get on this machine,
    judged without changing anything (lowering a priority is always allowed; raising one needs root,
    CAP_SYS_NICE or RLIMIT_NICE, setrlimit(2))."""
    import resource

    policy = SCHED_POLICIES[sched]
    user = os.environ.get("LP_NUM_THREADS")
    soft = resource.getrlimit(resource.RLIMIT_NICE)[0] if hasattr(resource, "RLIMIT_NICE") else 0
    can_raise = os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= 20 - READER_NICE
    return {
        "cpus": os.cpu_count(),
        "render_nice": int(nice),
        "render_sched": policy
        if hasattr(os, policy) and hasattr(os, "sched_setscheduler")
        else "not available",
        "lp_num_threads": f"{user} (set by the user)" if user is not None else lp_num_threads(lp_threads),
        "reader_thread": f"nice {READER_NICE}"
        if can_raise
        else "default priority (raising it needs CAP_SYS_NICE)",
    }
