"""Real-time settings cover the whole process: every thread of a running slave and master,
Zenoh's included, is SCHED_FIFO at ``--realtime-priority`` on the ``--cpu`` given, with the
memory locked (``common.rtloop.configure_realtime``, applied before the Zenoh session opens).

Needs root (or CAP_SYS_NICE and an unlimited RLIMIT_MEMLOCK): skipped otherwise.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.test_processes import endpoint, log_has, master, procs, slave, wait_until

__all__ = ["endpoint", "procs"]  # fixtures, re-exported for pytest

pytestmark = pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() != 0 or (os.cpu_count() or 1) < 2,
    reason="needs root (SCHED_FIFO, mlockall) and two CPUs")

PRIORITY = 10  # low: the test shares the machine


def threads(pid: int) -> list[int]:
    return [int(tid) for tid in os.listdir(f"/proc/{pid}/task")]


def locked_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    raise AssertionError("no VmLck in /proc/PID/status")


def check_whole_process(pid: int, cpu: int, io_cpu: int | None = None) -> None:
    tids = threads(pid)
    # the interpreter's thread and Zenoh's (its runtime starts several): not one thread only
    assert len(tids) > 3, tids
    wrong = []
    for tid in tids:
        try:
            policy = os.sched_getscheduler(tid)
            priority = os.sched_getparam(tid).sched_priority
            cpus = os.sched_getaffinity(tid)
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
        comm = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
        # the loop runs in the main thread; with --io-cpu every other thread is there
        where = cpu if io_cpu is None or tid == pid else io_cpu
        if policy != os.SCHED_FIFO or priority != PRIORITY or cpus != {where}:
            wrong.append((tid, comm, policy, priority, sorted(cpus)))
    assert not wrong, (f"threads not SCHED_FIFO {PRIORITY} on CPU {cpu} (the loop) and "
                       f"{cpu if io_cpu is None else io_cpu} (the others): {wrong}")
    assert locked_kib(pid) > 10_000  # mlockall: the interpreter, numpy, Pinocchio, Zenoh


def test_every_thread_of_both_processes_is_fifo_pinned_and_locked(endpoint, tmp_path, procs):
    rt = ["--realtime-priority", str(PRIORITY), "--lock-memory", "--cpu"]
    s = slave(endpoint, tmp_path, procs, *rt, "1")
    m = master(endpoint, tmp_path, procs, "master", *rt, "0")
    # engaged: the session is connected and messages flow both ways, so every thread Zenoh
    # starts for a link exists by now
    assert wait_until(lambda: log_has(s, "-> engaged"), 60.0), s.log.read_text()[-3000:]
    check_whole_process(s.popen.pid, 1)
    check_whole_process(m.popen.pid, 0)
    for p in (m, s):
        code, _ = p.stop()
        assert code == 0, p.log.read_text()[-2000:]
        assert "real-time setup incomplete" not in p.log.read_text()


def test_io_cpu_puts_zenohs_threads_apart_from_the_loop(endpoint, tmp_path, procs):
    rt = ["--realtime-priority", str(PRIORITY), "--lock-memory", "--cpu"]
    s = slave(endpoint, tmp_path, procs, *rt, "1", "--io-cpu", "0")
    m = master(endpoint, tmp_path, procs, "master", *rt, "0", "--io-cpu", "1")
    assert wait_until(lambda: log_has(s, "-> engaged"), 60.0), s.log.read_text()[-3000:]
    check_whole_process(s.popen.pid, 1, io_cpu=0)
    check_whole_process(m.popen.pid, 0, io_cpu=1)
    for p in (m, s):
        code, _ = p.stop()
        assert code == 0, p.log.read_text()[-2000:]
        assert "real-time setup incomplete" not in p.log.read_text()
