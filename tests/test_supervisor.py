"""The slave supervisor's state machine (slave.supervisor), cycle by cycle on a simulated clock.

Each test drives :class:`SlaveSupervisor` with the :class:`MasterView` a node would build from
the master's messages: the dead-man and request flags, freshness by arrival and by echo, the
handle speed, the release count and a second-master conflict.
"""

from __future__ import annotations

import dataclasses

import pytest

from common.config import SupervisorConfig
from slave.supervisor import MasterView, SlaveSupervisor, SupervisorState

MS = 1_000_000
IDLE, ENGAGED, HOLD, FAULT = (SupervisorState.IDLE, SupervisorState.ENGAGED,
                              SupervisorState.HOLD, SupervisorState.FAULT)


class Master:
    """A master seen by the slave: one message per 1 ms cycle, fresh unless told otherwise."""

    def __init__(self, stream: int = 1):
        self.stream = stream
        self.live = False
        self.releases = 0
        self.speed = 0.0
        self.age_ns = 0
        self.round_trip_ns: int | None = 2 * MS
        self.conflict = ""

    def press(self) -> None:
        self.live = True

    def release(self) -> None:
        self.live = False

    def view(self) -> MasterView:
        if not self.live:
            self.releases += 1  # every message sent while released is one more release
        return MasterView(age_ns=self.age_ns, round_trip_age_ns=self.round_trip_ns,
                          live_flags=self.live, speed=self.speed, releases=self.releases,
                          stream_id=self.stream, conflict=self.conflict)


class Run:
    def __init__(self, config: SupervisorConfig | None = None):
        self.sup = SlaveSupervisor(config or SupervisorConfig(), 1e-3)
        self.t = 0

    def cycles(self, master: Master, n: int, **kw) -> list[SupervisorState]:
        states = []
        for _ in range(n):
            self.t += MS
            states.append(self.sup.update(self.t, master.view(), **kw))
        return states

    def until(self, master: Master, state: SupervisorState, limit: int = 2000) -> int:
        """Cycles until ``state``; fails after ``limit``."""
        for n in range(1, limit + 1):
            if self.cycles(master, 1)[0] is state:
                return n
        pytest.fail(f"not {state} after {limit} cycles: {self.sup.reason}")


def engaged_run() -> tuple[Run, Master]:
    run, master = Run(), Master()
    run.cycles(master, 5)  # released: arms
    master.press()
    run.until(master, ENGAGED)
    return run, master


def test_press_after_a_release_engages_after_the_clean_time() -> None:
    run, master = Run(), Master()
    assert run.cycles(master, 50) == [IDLE] * 50
    master.press()
    n = run.until(master, ENGAGED)
    assert n == 101  # clean_before_engage_ms = 100: the 101st live cycle
    assert run.sup.reason.startswith("fresh request")


def test_a_request_held_from_the_start_never_engages() -> None:
    """A restarted slave, or a new master stream, seen already requesting: no edge, no torque."""
    run, master = Run(), Master()
    master.press()
    assert set(run.cycles(master, 3000)) == {IDLE}
    master.release()
    run.cycles(master, 1)
    master.press()
    assert run.until(master, ENGAGED) == 101


def test_releasing_goes_to_hold_in_the_same_cycle_then_torque_off() -> None:
    run, master = engaged_run()
    master.release()  # the message no longer has DEADMAN and ENGAGE_REQUEST both
    assert run.cycles(master, 1) == [HOLD]
    assert run.sup.reason == "dead-man released"
    n = run.until(master, IDLE)
    assert 195 <= n <= 202  # torque_off_after_ms = 200 without a live message


def test_a_release_overwritten_in_the_mailbox_still_holds() -> None:
    run, master = engaged_run()
    view = master.view()
    # the newest message is live again, but a release was accepted in between
    run.t += MS
    state = run.sup.update(run.t, dataclasses.replace(view, releases=view.releases + 1))
    assert state is HOLD


def test_hold_needs_a_fresh_request_to_reengage() -> None:
    run, master = engaged_run()
    master.age_ns = 25 * MS  # the link stalls: no master message for 25 ms
    assert run.cycles(master, 1) == [HOLD]
    master.age_ns = 0  # it comes back, still requesting: no re-engagement by itself
    assert set(run.cycles(master, 150)) == {HOLD}
    master.release()
    run.cycles(master, 2)
    master.press()
    assert run.until(master, ENGAGED) == 101


def test_stale_by_echo_holds_however_recent_the_arrival() -> None:
    """A burst queued during an outage arrives now but echoes old slave messages."""
    run, master = engaged_run()
    master.round_trip_ns = 500 * MS
    assert run.cycles(master, 1) == [HOLD]
    assert "stale" in run.sup.reason
    master.release()
    run.cycles(master, 2)
    master.press()
    assert set(run.cycles(master, 300)) <= {HOLD, IDLE}  # never engaged on stale input


def test_a_message_delayed_by_queueing_is_stale_even_without_an_echo() -> None:
    run, master = engaged_run()
    master.round_trip_ns = None  # a master that echoes nothing: its send times still tell
    assert run.cycles(master, 5) == [ENGAGED] * 5
    view = dataclasses.replace(master.view(), delay_excess_ns=400 * MS)  # queued 0.4 s
    run.t += MS
    assert run.sup.update(run.t, view) is HOLD


def test_no_engagement_onto_a_moving_handle() -> None:
    run, master = Run(), Master()
    run.cycles(master, 2)
    master.press()
    master.speed = 0.115  # m/s, the hand still moving
    assert ENGAGED not in run.cycles(master, 1000)
    master.speed = 0.005  # nearly at rest
    assert run.cycles(master, 1) == [ENGAGED]


def test_a_second_master_holds_and_blocks_engagement_until_it_is_gone() -> None:
    run, master = engaged_run()
    master.conflict = "two masters: streams 0000000000000001 and 0000000000000bad"
    assert run.cycles(master, 1) == [HOLD]
    assert run.sup.reason.startswith("two masters")
    assert run.sup.status()["conflict"].startswith("two masters")
    master.release()
    run.cycles(master, 2)
    master.press()
    assert ENGAGED not in run.cycles(master, 150)
    master.conflict = ""
    assert run.until(master, ENGAGED) == 101
    assert run.sup.status()["conflict"] == ""


def test_a_new_master_stream_must_show_its_own_release() -> None:
    run, master = Run(), Master(stream=1)
    run.cycles(master, 5)  # stream 1 released: armed
    other = Master(stream=2)
    other.press()
    assert ENGAGED not in run.cycles(other, 500)


def test_late_cycle_holds_and_fault_latches() -> None:
    run, master = engaged_run()
    assert run.cycles(master, 1, lateness_ns=11 * MS) == [HOLD]
    assert run.sup.late_holds == 1
    assert run.cycles(master, 1, hal_fault="drive 1: over-current") == [FAULT]
    master.release()
    run.cycles(master, 2)
    master.press()
    assert set(run.cycles(master, 300)) == {FAULT}
