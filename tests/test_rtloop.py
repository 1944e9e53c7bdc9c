"""Tests of the fixed-rate loop (common.rtloop): fake-clock timing logic, a generous real run,
GC handling and configure_realtime without privileges."""

from __future__ import annotations

import errno
import gc
import logging
import os
import threading

import pytest

from common import rtloop
from common.rtloop import RateLoop, configure_realtime

PERIOD_NS = 1_000_000
START_NS = 5_000_000_000


class FakeClock:
    """Monotonic ns clock that moves only when slept on, worked in, or (``tick_ns``) read."""

    def __init__(self, tick_ns: int = 0, oversleep_ns: int = 0) -> None:
        self.now = START_NS
        self.tick_ns = tick_ns
        self.oversleep_ns = oversleep_ns
        self.sleeps: list[float] = []

    def __call__(self) -> int:
        self.now += self.tick_ns
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0.0
        self.sleeps.append(seconds)
        self.now += round(seconds * 1e9) + self.oversleep_ns

    def work(self, ns: int) -> None:
        self.now += ns


def make_loop(clock: FakeClock, step, **kwargs) -> RateLoop:
    kwargs.setdefault("spin_s", 0.0)
    return RateLoop(step, 0.001, clock=clock, sleep=clock.sleep, **kwargs)


class Recorder:
    """Step callback recording (cycle_index, t_deadline_ns, start time); optional work per index."""

    def __init__(self, clock: FakeClock, work_ns: dict[int, int] | None = None) -> None:
        self.clock = clock
        self.work_ns = work_ns or {}
        self.calls: list[tuple[int, int, int]] = []

    def __call__(self, index: int, t_deadline_ns: int) -> None:
        self.calls.append((index, t_deadline_ns, self.clock.now))
        self.clock.work(self.work_ns.get(index, 0))


def test_on_time_cycles_run_on_absolute_deadlines() -> None:
    clock = FakeClock()
    step = Recorder(clock, {i: 300_000 for i in range(10)})  # 0.3 ms of work each cycle
    stats = make_loop(clock, step).run(max_cycles=10)
    t0 = step.calls[0][1]
    assert [(i, d) for i, d, _ in step.calls] == [(i, t0 + i * PERIOD_NS) for i in range(10)]
    assert all(start == deadline for _, deadline, start in step.calls)
    assert stats.cycles == 10 and stats.late == 0 and stats.missed == 0 and stats.overruns == 0
    assert stats.max_lateness_us == 0.0 and stats.mean_period_us == pytest.approx(1000.0)
    assert stats.compute_p50_us == pytest.approx(300.0) and stats.compute_max_us == 300.0


def test_late_cycle_is_counted_but_not_missed() -> None:
    clock = FakeClock()
    step = Recorder(clock, {3: 1_600_000})  # cycle 3 overruns into cycle 4 by 0.6 ms
    stats = make_loop(clock, step).run(max_cycles=8)
    assert [i for i, _, _ in step.calls] == list(range(8))
    assert stats.late == 1 and stats.missed == 0 and stats.overruns == 1
    assert stats.max_lateness_us == pytest.approx(600.0)
    index4 = step.calls[4]
    assert index4[2] - index4[1] == 600_000  # started 0.6 ms after its deadline


def test_late_threshold_is_configurable() -> None:
    clock = FakeClock()
    step = Recorder(clock, {3: 1_600_000})
    stats = make_loop(clock, step, late_threshold_s=700e-6).run(max_cycles=8)
    assert stats.late == 0


def test_missed_deadlines_skip_forward_without_catch_up_burst() -> None:
    clock = FakeClock()
    step = Recorder(clock, {2: 3_500_000})  # 3.5 ms stall in cycle 2
    stats = make_loop(clock, step).run(max_cycles=6)
    indices = [i for i, _, _ in step.calls]
    assert indices == [0, 1, 2, 5, 6, 7]  # deadlines 3 and 4 skipped
    assert stats.missed == 2 and stats.late == 1 and stats.cycles == 6
    assert stats.max_lateness_us == pytest.approx(2500.0)  # measured from deadline 3
    t0 = step.calls[0][1]
    for index, deadline, start in step.calls:
        assert deadline == t0 + index * PERIOD_NS  # the index names the deadline
        assert 0 <= start - deadline < PERIOD_NS
    assert [start - deadline for _, deadline, start in step.calls] == [0, 0, 0, 500_000, 0, 0]
    # no burst: one single cycle ran for the three deadlines 3, 4 and 5
    starts = [start for _, _, start in step.calls]
    assert sum(t0 + 3 * PERIOD_NS <= s < t0 + 6 * PERIOD_NS for s in starts) == 1


def test_long_stall_counts_every_skipped_deadline() -> None:
    clock = FakeClock()
    step = Recorder(clock, {0: 50_250_000})  # 50.25 ms stall
    stats = make_loop(clock, step).run(max_cycles=3)
    assert [i for i, _, _ in step.calls] == [0, 50, 51]
    assert stats.missed == 49 and stats.cycles == 3


def test_oversleeping_scheduler_makes_every_cycle_late() -> None:
    clock = FakeClock(oversleep_ns=700_000)
    step = Recorder(clock)
    stats = make_loop(clock, step).run(max_cycles=20)
    assert stats.missed == 0
    assert stats.late == 19  # all but the first, which starts right away
    assert stats.p50_lateness_us == pytest.approx(700.0)
    assert stats.max_lateness_us == pytest.approx(700.0)


def test_spin_sleeps_until_shortly_before_then_busy_waits() -> None:
    clock = FakeClock(tick_ns=1_000)  # each clock read takes 1 us
    step = Recorder(clock)
    stats = make_loop(clock, step, spin_s=200e-6).run(max_cycles=10)
    assert stats.cycles == 10 and stats.late == 0 and stats.missed == 0
    assert clock.sleeps, "the loop should sleep the first part of each wait"
    assert all(s <= 0.0008 for s in clock.sleeps)  # never sleeps into the spin window
    assert all(0 <= start - deadline <= 5_000 for _, deadline, start in step.calls)


def test_duration_stops_on_deadlines() -> None:
    clock = FakeClock()
    stats = make_loop(clock, Recorder(clock)).run(duration_s=0.010)
    assert stats.cycles == 10


def test_stop_from_step_ends_before_next_cycle() -> None:
    clock = FakeClock()
    calls: list[int] = []

    def step(index: int, _t: int) -> None:
        calls.append(index)
        if index == 4:
            loop.stop()

    loop = make_loop(clock, step)
    assert loop.run().cycles == 5
    assert calls == [0, 1, 2, 3, 4]
    assert loop.run(max_cycles=3).cycles == 3  # a stop does not stick to later runs


def test_stop_from_another_thread_real_clock() -> None:
    loop = RateLoop(lambda _i, _t: None, 0.001, spin_s=0.0)
    result: list[object] = []
    thread = threading.Thread(target=lambda: result.append(loop.run()))
    thread.start()
    threading.Event().wait(0.05)
    loop.stop()
    thread.join(timeout=5.0)
    assert not thread.is_alive()
    assert result and result[0].cycles >= 1  # type: ignore[attr-defined]


def test_reentrant_run_is_refused() -> None:
    clock = FakeClock()
    errors: list[Exception] = []

    def step(_i: int, _t: int) -> None:
        try:
            loop.run(max_cycles=1)
        except RuntimeError as exc:
            errors.append(exc)

    loop = make_loop(clock, step)
    loop.run(max_cycles=2)
    assert len(errors) == 2 and not loop.running


def test_ring_buffer_window_and_to_dict() -> None:
    clock = FakeClock()
    loop = make_loop(clock, Recorder(clock), history=8)
    stats = loop.run(max_cycles=20)
    assert stats.window == 8 and stats.cycles == 20
    as_dict = stats.to_dict()
    for key in (
        "cycles",
        "late",
        "missed",
        "max_lateness_us",
        "p50_lateness_us",
        "p99_lateness_us",
        "mean_period_us",
        "compute_p99_us",
        "overruns",
    ):
        assert key in as_dict
    assert loop.stats() == stats


def test_gc_disabled_while_running_and_restored() -> None:
    clock = FakeClock()
    seen: list[bool] = []
    was_enabled = gc.isenabled()
    gc.enable()
    try:
        make_loop(clock, lambda _i, _t: seen.append(gc.isenabled())).run(max_cycles=3)
        assert seen == [False, False, False]
        assert gc.isenabled() and gc.get_freeze_count() == 0
        seen.clear()
        make_loop(clock, lambda _i, _t: seen.append(gc.isenabled()), gc_control=False).run(
            max_cycles=2
        )
        assert seen == [True, True]
    finally:
        if not was_enabled:
            gc.disable()


def test_gc_collects_only_in_slack_time() -> None:
    clock = FakeClock()
    stats = make_loop(clock, Recorder(clock), gc_collect_every=5).run(max_cycles=20)
    assert stats.gc_collections == 4
    busy = Recorder(clock, {i: 900_000 for i in range(20)})  # 0.1 ms of slack only
    stats = make_loop(clock, busy, gc_collect_every=5).run(max_cycles=20)
    assert stats.gc_collections == 0
    stats = make_loop(clock, Recorder(clock), gc_collect_every=None).run(max_cycles=20)
    assert stats.gc_collections == 0


def test_exception_in_step_propagates_and_restores_gc() -> None:
    clock = FakeClock()

    def step(index: int, _t: int) -> None:
        if index == 2:
            raise KeyError("boom")

    loop = make_loop(clock, step)
    enabled_before = gc.isenabled()
    with pytest.raises(KeyError):
        loop.run()
    assert gc.isenabled() == enabled_before and not loop.running
    assert loop.stats().cycles == 2


def test_invalid_arguments() -> None:
    for kwargs in ({"period_s": 0.0}, {"spin_s": -1.0}, {"history": 0}, {"gc_collect_every": 0}):
        with pytest.raises(ValueError):
            RateLoop(lambda _i, _t: None, **kwargs)


def test_real_time_short_run_generous_bounds() -> None:
    """200 cycles at 1 kHz on the real clock; bounds are loose, the machine is shared."""
    indices: list[int] = []
    loop = RateLoop(lambda i, _t: indices.append(i), 0.001)
    stats = loop.run(max_cycles=200)
    assert stats.cycles == 200 and len(indices) == 200
    assert indices == sorted(set(indices))  # strictly increasing deadline indices
    assert stats.cycles + stats.missed == indices[-1] + 1
    # absolute deadlines: never faster than the period; on a loaded shared machine it can be
    # slower (late and skipped cycles), so the upper bound only says the loop is not stuck
    assert 900.0 <= stats.mean_period_us <= 5000.0
    assert stats.max_lateness_us >= stats.p99_lateness_us >= stats.p50_lateness_us >= 0.0


def test_real_time_without_spinning() -> None:
    stats = RateLoop(lambda _i, _t: None, 0.002, spin_s=0.0).run(duration_s=0.2)
    assert 50 <= stats.cycles + stats.missed <= 101
    assert 1800.0 <= stats.mean_period_us <= 10000.0  # see the 1 kHz test


# --- configure_realtime ----------------------------------------------------------------------


def test_configure_realtime_nothing_requested(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="common.rtloop"):
        setup = configure_realtime()
    assert setup.priority is None and not setup.memory_locked and setup.cpus is None
    assert setup.failures == () and not caplog.records


def test_configure_realtime_without_privileges_warns_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Simulates an unprivileged process (tests may run as root: never apply real SCHED_FIFO
    or mlockall to the test process)."""

    def denied(*_args: object) -> None:
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    def no_memlock() -> None:
        raise OSError(errno.ENOMEM, os.strerror(errno.ENOMEM))

    monkeypatch.setattr(os, "sched_setscheduler", denied, raising=False)
    monkeypatch.setattr(os, "sched_setaffinity", denied, raising=False)
    monkeypatch.setattr(rtloop, "_mlockall", no_memlock)
    with caplog.at_level(logging.WARNING, logger="common.rtloop"):
        setup = configure_realtime(priority=80, lock_memory=True, cpus=[0])
    assert setup.priority is None and not setup.memory_locked and setup.cpus is None
    assert len(setup.failures) == 3
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "SCHED_FIFO" in warnings[0].getMessage() and "mlockall" in warnings[0].getMessage()


def test_configure_realtime_applies_what_is_permitted(monkeypatch: pytest.MonkeyPatch) -> None:
    locked: list[bool] = []
    monkeypatch.setattr(rtloop, "_mlockall", lambda: locked.append(True))
    current = frozenset(os.sched_getaffinity(0))
    setup = configure_realtime(lock_memory=True, cpus=current)  # same affinity: no change
    assert setup.memory_locked and locked == [True]
    assert setup.cpus == current and setup.failures == ()


def test_configure_realtime_rejects_invalid_requests() -> None:
    with pytest.raises(ValueError):
        configure_realtime(priority=1000)
    with pytest.raises(ValueError):
        configure_realtime(cpus=[])


def test_pin_calling_thread_moves_only_that_thread(monkeypatch: pytest.MonkeyPatch,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    calls: list[tuple[int, frozenset[int]]] = []
    monkeypatch.setattr(os, "sched_setaffinity", lambda tid, cpus: calls.append((tid, cpus)))
    monkeypatch.setattr(os, "sched_getaffinity", lambda tid: {1})
    assert rtloop.pin_calling_thread([1]) == frozenset({1})
    assert calls == [(threading.get_native_id(), frozenset({1}))]
    with pytest.raises(ValueError, match="at least one CPU"):
        rtloop.pin_calling_thread([])

    def denied(*_args: object) -> None:
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    monkeypatch.setattr(os, "sched_setaffinity", denied)
    with caplog.at_level(logging.WARNING, logger="common.rtloop"):
        assert rtloop.pin_calling_thread([1]) is None
    assert "loop's thread not pinned to [1]" in caplog.text
