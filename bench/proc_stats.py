"""CPU time and peak memory of a process, read from /proc (psutil is not a dependency).

The server runs in its own process: its CPU time is `utime + stime` of /proc/PID/stat and
its peak resident set is `VmHWM` of /proc/PID/status; writing 5 to /proc/PID/clear_refs
resets that peak (Linux >= 4.0), so each configuration reports its own peak. The in-process
floor runs in the bench process: its CPU time comes from `resource.getrusage` (every
thread), its peak from /proc/self the same way (or the lifetime `ru_maxrss` where the peak
cannot be reset).
"""

from __future__ import annotations

import os
import resource
import time
from dataclasses import dataclass


def cpu_seconds(pid: int | None = None) -> float:
    """User + system CPU seconds of `pid` (None: this process, all threads)."""
    if pid is None:
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return usage.ru_utime + usage.ru_stime
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()  # the name in (...) may hold spaces
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime, stime (fields 14, 15)


def peak_rss_mb(pid: int | None = None) -> float:
    """Peak resident set (VmHWM) in MiB since start or the last `reset_peak_rss`."""
    try:
        with open(f"/proc/{pid or 'self'}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024  # kB
    except OSError:
        if pid is not None:
            raise
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def reset_peak_rss(pid: int | None = None) -> bool:
    """Start a new peak-RSS window; False where the kernel does not allow it."""
    try:
        with open(f"/proc/{pid or 'self'}/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


@dataclass(frozen=True)
class Usage:
    """What a process used during one measured window."""

    cpu_s: float
    wall_s: float
    peak_rss_mb: float
    peak_since_start: bool  # True: the peak could not be reset, it covers the whole life

    @property
    def cpu_cores(self) -> float:
        """Average cores busy (CPU seconds per wall second; this machine has os.cpu_count())."""
        return self.cpu_s / self.wall_s if self.wall_s > 0 else 0.0


class UsageMeter:
    """Measure one process over a window: `start()`, run, `stop()` -> `Usage`.

    Args:
        pid: the process (None: this one).
    """

    def __init__(self, pid: int | None = None) -> None:
        self.pid = pid
        self._cpu0 = self._t0 = 0.0
        self._reset = False

    def start(self) -> None:
        """Open the window (and a new peak-RSS window where allowed)."""
        self._reset = reset_peak_rss(self.pid)
        self._cpu0, self._t0 = cpu_seconds(self.pid), time.perf_counter()

    def stop(self) -> Usage:
        """Close the window."""
        cpu, wall = cpu_seconds(self.pid) - self._cpu0, time.perf_counter() - self._t0
        return Usage(cpu, wall, peak_rss_mb(self.pid), peak_since_start=not self._reset)
