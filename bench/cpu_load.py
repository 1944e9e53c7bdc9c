"""The foreign CPU load during a benchmark, one definition for every bench in this folder.

The machine's busy time (``/proc/stat``: user, nice, system, irq, softirq) over a stretch, less
the CPU time of the benchmark's own processes (``/proc/PID/stat``: utime, stime, and cutime,
cstime of their waited-for children), as a share of all CPUs: the load the machine's other users
got while the benchmark ran. The kernel accounts the two by different ticks, so read it to about
±10 %.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

__all__ = ["ForeignLoad", "machine_ticks", "process_ticks"]


def machine_ticks() -> tuple[int, int, int]:
    """(busy, steal, total) clock ticks of all CPUs since boot."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = fields[:8]
    busy = user + nice + system + irq + softirq
    return busy, steal, busy + idle + iowait + steal


def process_ticks(pid: int | str = "self") -> int:
    """A process's CPU time and its waited-for children's, in clock ticks (0 once it is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return sum(int(v) for v in stat[stat.rindex(")") + 2:].split()[11:15])
    except (OSError, ValueError):
        return 0


class ForeignLoad:
    """Over a ``with`` block (or from construction to :meth:`stop`):

    - ``foreign``: the share of all CPUs busy with other work;
    - ``cores``: the same in CPUs' worth (1.0 = one core busy with other work);
    - ``own``: the share the benchmark's own processes took; ``steal``: the hypervisor's.

    ``pids`` are the processes counted as the benchmark's own besides this one (its nodes, a
    viewer); ``extra_own_s`` in :meth:`stop` adds CPU time measured some other way (a thread of
    another process).
    """

    def __init__(self, pids: Iterable[int] = ()) -> None:
        self.pids = ["self", *pids]
        self._machine = machine_ticks()
        self._own = self._own_ticks()

    def _own_ticks(self) -> int:
        return sum(process_ticks(pid) for pid in self.pids)

    def stop(self, extra_own_s: float = 0.0) -> ForeignLoad:
        busy, steal, total = (b - a for a, b in zip(self._machine, machine_ticks(), strict=True))
        own = self._own_ticks() - self._own + extra_own_s * os.sysconf("SC_CLK_TCK")
        total = max(1, total)
        self.foreign = max(0.0, busy - own) / total
        self.cores = self.foreign * (os.cpu_count() or 1)
        self.own = own / total
        self.steal = steal / total
        return self

    def __enter__(self) -> ForeignLoad:
        return self

    def __exit__(self, *exc) -> bool:
        self.stop()
        return False
