"""What of the machine this process may use."""

from __future__ import annotations

import os


def usable_cpu_ids() -> list[int]:
    """The ids of the CPUs this process may run on, ascending: its affinity mask where the OS keeps one (a
    `taskset`, or a run `bench learn --vs` pinned to one core), else every CPU of the machine."""
    try:
        return sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return list(range(os.cpu_count() or 1))


def usable_cpus() -> int:
    """How many CPUs this process may run on (see `usable_cpu_ids`)."""
    return len(usable_cpu_ids())
