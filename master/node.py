"""The master node: one 1 kHz cycle of device read, master half of the law, force out, publish.

The master's HAL says whether a person holds the dead-man switch (``HalReading.deadman``); the
master sends ``DEADMAN`` exactly then, and ``ENGAGE_REQUEST`` while the switch is held and its
HAL is healthy. A master HAL whose switch is "always held" (an explicit, logged opt-in of the
hardware file, ``deadman_always_held``) has no person to release and press it again, so the
master itself clears the request for ``REREQUEST_GAP_S`` whenever the slave has stayed out of
``ENGAGED`` for ``REREQUEST_AFTER_S`` while asked.

The master couples only while its own dead-man is held and the slave reports ``ENGAGED`` in
fresh messages of one slave stream: fresh means arrived within ``hold_after_ms``, echoing (if
anything) a master message sent within ``max_round_trip_ms`` of the master's own clock, and at
most ``max_delay_excess_ms`` later than the fastest slave message, so a burst of slave messages
queued during an outage never couples it. The slave decides engagement (it owns
the robot) and reports its pose in the master's frame, so the master half engages with zero
origins. Its coupling force ramps from 0 over ``engage_ramp_s``
like the slave's. Its lighter supervisor watches the slave's messages: after ``hold_after_ms``
without a valid one the force on the operator's hand is zero (HOLD), after
``torque_off_after_ms`` the device is disabled (IDLE). Its port of the coupling 2-port has a
passivity observer and controller (``common.passivity``): the force on the operator's hand
never lets out more energy than the slave has put in. With ``F_h ~= -F_cm`` (the device has
no force sensor) that port's input is also the energy the operator put in.
"""

from __future__ import annotations

import logging
import math
import time

import msgpack
import numpy as np

from common import recording
from common.config import NodeConfig
from common.hal import Hal, HalError, LifecycleState
from common.link import PeerLink
from common.messages import (
    LIVE_FLAGS,
    Flags,
    Freshness,
    MasterState,
    MessageError,
    Mode,
    SlaveState,
    StateEncoder,
)
from common.node import NodeBase, PeerInput
from common.passivity import CouplingPassivity
from common.teleop import PeerSignals, make_law

logger = logging.getLogger(__name__)

__all__ = ["MasterNode"]


class MasterNode(NodeBase):
    """The master side of one teleoperation link (module docstring)."""

    REREQUEST_AFTER_S = 1.0  # always-held dead-man: re-request after this long unanswered (s)
    REREQUEST_GAP_S = 0.02  # ... by clearing ENGAGE_REQUEST for this long (s)

    def __init__(self, config: NodeConfig, hal: Hal, link: PeerLink, clock=time.monotonic_ns):
        super().__init__(config, hal, link, clock)
        self.m = hal.n
        self.half, _ = make_law(config.law, self.gains)
        s = config.supervisor
        self.peer = PeerInput(link, SlaveState, self.m, stream_window_ms=s.stream_window_ms)
        self._freshness = Freshness.from_ms(s.hold_after_ms, s.max_round_trip_ms,
                                            s.max_delay_excess_ms)
        self._off_ns = round(s.torque_off_after_ms * 1e6)
        self._observe = getattr(hal, "observe_remote", None)  # what a (simulated) operator sees
        self.always_held = bool(getattr(hal, "deadman_always_held", False))
        if self.always_held:
            logger.warning("dead-man switch ALWAYS HELD (opt-in of the master HAL): nothing "
                           "tells whether a person holds the device")
        self.deadman = False
        self._requested_since_ns: int | None = None
        self._rerequest_until_ns = 0
        self.decouple_reason = ""
        self.mode = Mode.IDLE
        self.engaged_at_ns: int | None = None
        # the master's port of the coupling 2-port (common.passivity): -F_cm^T x_m' goes in,
        # which with F_h ~= -F_cm is also the energy the operator puts in
        self.coupling = CouplingPassivity(config.passivity, self.dt, "master")
        self.seq = 0
        self.encoder = StateEncoder(MasterState, self.stream_id, dim=self.m)
        self._no_force = np.zeros(self.m)  # read-only: F_cm when the coupling is off
        self._no_force.flags.writeable = False
        self.cycles = 0
        self.engagements = 0
        self.status_every = max(1, round(1.0 / (s.status_rate_hz * self.dt)))
        # what a recording of this node holds (common.recording; see the slave node)
        self.record_topics = recording.master_topics(self.m)
        self.recorder: recording.Recording | None = None

    def start(self) -> None:
        if self.hal.state is LifecycleState.UNCONFIGURED:
            self.hal.configure()
        self.hal.activate()

    def step(self, cycle: int, t_deadline_ns: int) -> None:
        t_start = self.clock()
        hal = self.hal
        r = hal.read(t_start)
        x_m, xd_m = r.q, r.v
        deadman = bool(r.deadman) and hal.state is not LifecycleState.FAULT
        if deadman != self.deadman:
            logger.info("dead-man %s", "held" if deadman else "released")
            self.deadman = deadman
        peer = self.peer
        oneway, rtt = peer.poll()  # the mailbox keeps only the newest accepted message
        slave = peer.newest
        age = peer.age_ns(t_start)
        conflict = peer.conflict(t_start)
        fresh = (self._freshness.arrived(age) and not conflict
                 and self._freshness.timely(peer.round_trip_age_ns(t_start), peer.delay_excess))
        age = math.inf if age is None else age
        slave_engaged = fresh and slave.mode is Mode.ENGAGED
        if self._observe is not None:
            self._observe(np.array(slave.force) if fresh else None, present=fresh,
                          coupled=self.mode is Mode.ENGAGED)
        if not deadman:
            why = "dead-man released"
        elif conflict:
            why = conflict
        elif not fresh:
            why = "slave silent or stale"
        elif not slave_engaged:
            why = "slave not engaged"
        else:
            why = ""
        slave_engaged = slave_engaged and deadman
        coupling = self.coupling
        if slave_engaged and self.mode is not Mode.ENGAGED:
            self.half.engage(np.zeros(self.m), np.zeros(self.m))
            self.engaged_at_ns = t_start
            self.engagements += 1
            coupling.engage(slave.energy_passed_J)
            logger.info("coupled: slave engaged")
        if slave_engaged:
            self.mode = Mode.ENGAGED
            coupling.observe(slave.energy_passed_J)
        else:
            coupling.disengage()
            if age > self._off_ns:
                self.mode = Mode.IDLE
            elif self.mode is Mode.ENGAGED:
                self.mode = Mode.HOLD
                logger.warning("decoupled: %s", why)
        self.decouple_reason = why
        F_cm = self._no_force
        if self.mode is Mode.ENGAGED:
            ramp_s = self.config.supervisor.engage_ramp_s
            ramp = 1.0 if ramp_s <= 0 else min(1.0, (t_start - self.engaged_at_ns) / (ramp_s * 1e9))
            signals = PeerSignals(np.array(slave.x), np.array(slave.xdot),
                                  np.array(slave.force))
            F_law = coupling.law_force(*self.half.split(x_m, xd_m, signals))
            F_cm = coupling.control(t_start, ramp * F_law, xd_m)
        try:
            if hal.state is LifecycleState.ACTIVE:
                F_cm = hal.write(t_start, F_cm)  # what the device applies (clipped)
            else:
                F_cm = self._no_force
        except (HalError, ValueError) as exc:
            hal.fault(f"write failed: {exc}")
            F_cm = self._no_force
        coupling.account_motion(F_cm, x_m)
        now = self.clock()
        flags = self._flags(t_start, deadman, fresh and slave.mode is Mode.ENGAGED)
        try:
            data = self.encoder.encode(
                self.seq, now, self.mode, flags, peer.echo(now),
                tuple(np.asarray(x_m, dtype=float).tolist()),  # the HAL's reading, as floats
                tuple(np.asarray(xd_m, dtype=float).tolist()), tuple(F_cm.tolist()),
                float(coupling.port.out),
                float(coupling.passed_J))
            self.link.publish_state(data)
        except MessageError as exc:
            logger.error("not publishing an invalid master state: %s", exc)
        self.seq += 1
        self.cycles += 1
        recorder = self.recorder
        if self.cycles % self.status_every == 0:
            status = self.status()
            self.link.publish_status(msgpack.packb(status, use_bin_type=True))
            if recorder is not None:
                recorder.add_status(t_deadline_ns, status)
        if recorder is not None:
            truth = getattr(hal, "truth", None)
            recorder.add(
                t_ns=t_deadline_ns, cycle=cycle, lateness_ns=t_start - t_deadline_ns,
                compute_ns=self.clock() - t_start, mode=int(self.mode), x=x_m,
                xdot=xd_m, F_cm=F_cm, F_h_true=np.nan if truth is None else truth,
                x_s=np.nan if slave is None else np.array(slave.x),
                F_e=np.nan if slave is None else np.array(slave.force),
                peer_seq=-1 if slave is None else slave.seq, rtt_ns=rtt, oneway_ns=oneway,
                coupling_J=coupling.observed_J, coupling_pc_active=coupling.active,
                coupling_port_J=coupling.port.net, coupling_passed_J=coupling.passed_J,
                peer_passed_J=np.nan if slave is None else slave.energy_passed_J,
                deadman=deadman,
            )

    def _flags(self, t_ns: int, deadman: bool, slave_engaged: bool) -> Flags:
        """DEADMAN and ENGAGE_REQUEST from the switch; TORQUE_ON and FAULT from the HAL."""
        hal = self.hal
        if hal.state is LifecycleState.FAULT:
            return Flags.FAULT
        flags = LIVE_FLAGS if deadman else Flags.NONE  # DEADMAN | ENGAGE_REQUEST
        if deadman and self.always_held:
            # no person can release and press again: re-request after a while unanswered
            if slave_engaged or self._requested_since_ns is None:
                self._requested_since_ns = t_ns
            elif t_ns - self._requested_since_ns > self.REREQUEST_AFTER_S * 1e9:
                self._rerequest_until_ns = t_ns + round(self.REREQUEST_GAP_S * 1e9)
                self._requested_since_ns = self._rerequest_until_ns
            if t_ns < self._rerequest_until_ns:
                flags &= ~LIVE_FLAGS
                flags |= Flags.DEADMAN
        if hal.state is LifecycleState.ACTIVE:
            flags |= Flags.TORQUE_ON
        return flags

    def status(self) -> dict:
        return {
            "side": "master",
            "robot": self.config.robot,
            "cycles": self.cycles,
            "mode": self.mode.name.lower(),
            "deadman": self.deadman,
            "decouple_reason": self.decouple_reason,
            "engagements": self.engagements,
            "hal": {"state": self.hal.state.value, "fault": self.hal.fault_reason,
                    **self.hal.status_counters()},
            "coupling": self.coupling.status(),
            "messages": self.peer.counters(),
            "loop": self.loop_stats(),
            "recording": None if self.recorder is None else self.recorder.counters(),
        }
