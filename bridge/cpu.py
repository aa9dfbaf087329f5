"""Which CPU a SITL process runs on (``--cpu``): one CPU for a lockstep pair.

A lockstep plant and controller never compute at the same time: each waits for the other's
datagram. On one CPU, handing over is a context switch; across two CPUs it wakes an idle CPU,
and on a virtual machine a halted virtual CPU is woken through the hypervisor. Measured on the
project's 2-core VM (``benchmarks/sitl_loop.py`` prints both every run): a UDP round trip on
loopback costs 15 µs on one CPU and 100 µs across two, and where the scheduler puts the two
processes changes from run to run, so an unpinned lockstep run's speed varies by 2×.

``--cpu N`` pins the process to CPU N; ``--cpu auto`` (``demo``'s default) picks the highest CPU
this process may use, the same for both halves; ``--cpu none`` leaves placement to the scheduler.

In real time it is the other way round at 1 kHz: both processes wake from sleep with cold caches
every period and their work no longer fits one CPU's millisecond (measured: 927 periods/s and a
telemetry→setpoint p99 of 1.2 ms on one CPU, 968/s and 0.67 ms unpinned, same run). Leave a
real-time pair unpinned.
"""

from __future__ import annotations

import os


def allowed() -> list[int]:
    """The CPUs this process may run on (its affinity mask; all of them where there is none)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def resolve(text: str | None) -> int | None:
    """``--cpu`` text → a CPU number, or None for no pinning. Raises ValueError naming the
    value and the CPUs there are."""
    if text is None or text.strip().lower() in ("", "none"):
        return None
    cpus = allowed()
    if text.strip().lower() == "auto":
        return cpus[-1]
    try:
        cpu = int(text)
    except ValueError:
        raise ValueError(f"{text!r} is not a CPU number, 'auto' or 'none'") from None
    if cpu not in cpus:
        raise ValueError(f"CPU {cpu} is not one of this process's CPUs ({', '.join(map(str, cpus))})")
    return cpu


def pin(text: str | None) -> int | None:
    """Pin this process as ``--cpu`` says; return the CPU (None: not pinned)."""
    cpu = resolve(text)
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    return cpu
