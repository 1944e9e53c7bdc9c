"""The slave node: one 1 kHz cycle of HAL read, teleoperation law, MBFC, supervisor, publish.

Each cycle, on its absolute deadline:

1. ``hal.read``: joint positions and velocities, the F/T wrench (tared before engaging);
2. forward kinematics: the tool's task-space position and velocity, ``F_e`` in the task frame;
3. the newest master message of the one master stream the slave is coupled to (validated in
   the transport's callback; bad ones and other streams' are counted and dropped);
4. the supervisor: dead-man, freshness by the slave's own clock, a second master, watchdogs
   and the state machine (``slave.supervisor``);
5. ENGAGED: ``F_cs`` from the slave half of the law, the coupling's passivity controller
   (``common.passivity``: this side never lets out more energy than the master put in), the
   supervisor's slave-port passivity controller, then MBFC (or ``tau = J^T F_cs``); HOLD: joint
   damping only; IDLE and FAULT: torque off;
6. ``hal.write`` of ``tau + g``: the one clip, the HAL's, which returns what the actuators
   will apply; MBFC's model advances with that (``ModelBasedForceController.apply``) and the
   supervisor accounts the slave port's energy from it (eq. 5 with the applied ``tau_d``), the
   coupling observer its port of the coupling 2-port;
7. the :class:`~common.messages.SlaveState` message, and the status message at
   ``status_rate_hz``.

Under a real-time loop the slave moves its deadlines, by at most ``control.phase_align_us``
per period, until the master's messages arrive in the middle of its idle time
(``common.rtloop.PhaseAligner``): never while a cycle computes, when the receive would wait
for the cycle's end and the message for the next cycle.

With ``--record``, each cycle's compute time is split into phases (``phase_ns``): HAL read;
kinematics, receive, supervisor and law; MBFC; HAL write (the sim HAL steps its plant here);
accounting, encode and publish. ``prev_step_ns`` is the previous cycle's whole step, its status
message and its recording included (what the loop's deadline sees).

Engagement never makes the slave jump: the coupling origins are the two sides' poses at the
moment of engaging, MBFC restarts at the robot's velocity, and the coupling gains ramp from 0
over ``engage_ramp_s``. The slave reports its tool position mapped into the master's frame
(``x_s - x_s0 + x_m0``), so the master's half needs no origins of its own.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import msgpack
import numpy as np

from common import model as robot_model
from common import recording
from common.config import NodeConfig
from common.hal import Hal, HalError, LifecycleState, all_finite
from common.link import PeerLink
from common.mbfc import ModelBasedForceController, check_gains
from common.messages import (
    Flags,
    MasterState,
    MessageError,
    Mode,
    SlaveState,
    StateEncoder,
    is_live,
)
from common.node import NodeBase, PeerInput
from common.passivity import CouplingPassivity
from common.rtloop import PhaseAligner
from common.teleop import PeerSignals, make_law
from slave.supervisor import MasterView, SlaveSupervisor, SupervisorState

logger = logging.getLogger(__name__)

__all__ = ["SlaveNode"]

_MODE = {
    SupervisorState.IDLE: Mode.IDLE,
    SupervisorState.ENGAGED: Mode.ENGAGED,
    SupervisorState.HOLD: Mode.HOLD,
    SupervisorState.FAULT: Mode.FAULT,
}
STATE_CODES = {s: i for i, s in enumerate(SupervisorState)}


class SlaveNode(NodeBase):
    """The slave side of one teleoperation link (module docstring).

    Args:
        config: the node's config.
        hal: a configured-or-not slave HAL (configured here).
        link: the slave's end of the link (:class:`common.link.PeerLink`): the Zenoh
            ``common.transport.Link``, or ``sim.network.SimulatedLink`` in lockstep.
        clock: the node's clock, integer ns (monotonic; ``sim.network.SimClock`` in lockstep).
    """

    def __init__(self, config: NodeConfig, hal: Hal, link: PeerLink, clock=time.monotonic_ns):
        super().__init__(config, hal, link, clock)
        c = config.control
        self.model = robot_model.load(config.robot)
        if self.model.nv != hal.n:
            raise HalError(f"robot {config.robot} has {self.model.nv} joints, the HAL {hal.n}")
        self.axes = np.array(config.task_axes, dtype=np.intp)  # indexes a copy, never a view
        self.m = len(self.axes)
        _, self.half = make_law(config.law, self.gains)
        self.mbfc = None
        if config.mbfc:  # refuse gains that break MBFC's discrete passivity bound (ConfigError)
            check_gains(self.model, c.kv, c.period, robot=config.robot, epsilon=c.epsilon)
            # no torque_limit: the HAL's clip is the only one (command, then apply)
            self.mbfc = ModelBasedForceController(self.model.clone(), epsilon=c.epsilon,
                                                  kv=c.kv)
        self.supervisor = SlaveSupervisor(config.supervisor, self.dt)
        # the slave's port of the coupling 2-port: observer and controller (common.passivity)
        self.coupling = CouplingPassivity(config.passivity, self.dt, "slave")
        self.peer = PeerInput(link, MasterState, self.m,
                              stream_window_ms=config.supervisor.stream_window_ms)
        self.seq = 0
        self.encoder = StateEncoder(SlaveState, self.stream_id, dim=self.m)
        self.tare = np.zeros(3)
        self.offset = np.zeros(self.m)  # x_m0 - x_s0: the slave pose in the master's frame
        self.status_every = max(1, round(1.0 / (config.supervisor.status_rate_hz * self.dt)))
        self.cycles = 0
        self.hal_errors = 0
        # the joint torque through the slave port in the last cycle (tau_d as the actuators
        # applied it, MBFC's velocity loop excluded; zero while the coupling is off): what
        # eq. 5 integrates against q'
        self.port_torque = np.zeros(self.model.nv)
        self._no_torque = np.zeros(self.model.nv)  # read-only: the torque when none goes
        self._no_torque.flags.writeable = False
        self._no_force = np.zeros(self.m)  # read-only: F_cs when the coupling is off
        self._no_force.flags.writeable = False
        # what a recording of this node holds; a common.recording.Recording set here gets
        # each cycle's numbers (one call: a copy into its recorder process's ring)
        self.record_topics = recording.slave_topics(self.model.nv, self.m)
        self.recorder: recording.Recording | None = None
        self._prev_step_ns = -1  # the previous cycle's whole step, its recording included
        self.phase = PhaseAligner(round(c.period * 1e9), round(c.phase_align_us * 1e3))

    # -- start-up ---------------------------------------------------------------------------
    def start(self) -> None:
        """Configure the HAL and tare the force sensor at rest (torque off)."""
        if self.hal.state is LifecycleState.UNCONFIGURED:
            self.hal.configure()
        t = self.clock()
        samples = [self.hal.read(t).wrench_sensor[:3] for _ in range(self.config.tare_samples)]
        self.tare = np.mean(samples, axis=0)
        logger.info("F/T tare (tool frame): %s N", np.round(self.tare, 4).tolist())

    # -- the cycle -----------------------------------------------------------------------------
    def step(self, cycle: int, t_deadline_ns: int) -> None:
        t_start = self.clock()
        lateness = t_start - t_deadline_ns
        hal, sup = self.hal, self.supervisor
        try:
            r = hal.read(t_start)
        except HalError as exc:
            self.hal_errors += 1
            hal.fault(f"read failed: {exc}")
            sup.fault(t_start, f"HAL read failed: {exc}")
            return
        t_read = self.clock()
        q, v = r.q, r.v
        if not all_finite(q, v, r.wrench_sensor):
            # no valid sample yet (a device has not answered): never control on it
            if hal.state is LifecycleState.ACTIVE:
                hal.fault("joint or force readings missing")
            q, v = self.model.neutral(), np.zeros(self.model.nv)
            r = dataclasses.replace(r, wrench_sensor=np.zeros(6))
        pos, R, J, xd = self.model.tool_state(q, v)
        g = self.model.gravity(q)  # compensated on top of the command (zero for a planar arm)
        F_e_world = R @ (r.wrench_sensor[:3] - self.tare)
        axes = self.axes
        x_s, xd_s, F_e = pos[axes], xd[axes], F_e_world[axes]
        J_task = J[axes]

        peer = self.peer
        taken = peer.taken
        oneway, rtt = peer.poll()  # the mailbox keeps only the newest accepted message
        master = peer.newest
        loop = self.loop
        if loop is not None and self.phase.slew_ns:  # a real-time loop: into the master's phase
            shift = self.phase.step(
                t_deadline_ns - peer.newest_t_receive_ns if peer.taken != taken else None,
                self._prev_step_ns)
            if shift:
                loop.shift(shift, self.phase.slew_ns)
        if master is None:
            view = MasterView(conflict=peer.conflict(t_start))
        else:
            view = MasterView(
                age_ns=t_start - peer.newest_t_receive_ns,
                round_trip_age_ns=peer.round_trip_age_ns(t_start),
                delay_excess_ns=peer.delay_excess,
                live_flags=is_live(master.flags),
                speed=math.hypot(*master.xdot),  # validated floats: finite, bounded
                releases=peer.receiver.released, stream_id=peer.receiver.stream_id,
                conflict=peer.conflict(t_start))
        before = sup.state
        state = sup.update(t_start, view,
                           hal_fault=hal.fault_reason if hal.state is LifecycleState.FAULT
                           else "", lateness_ns=lateness)

        coupling = self.coupling
        if state is SupervisorState.ENGAGED and before is not SupervisorState.ENGAGED:
            x_m0 = np.array(master.x)
            self.half.engage(x_m0, x_s)
            self.offset = x_m0 - x_s
            if self.mbfc is not None:
                self.mbfc.reset(v, q)
            coupling.engage(master.energy_passed_J)
        elif state is not SupervisorState.ENGAGED and coupling.engaged:
            coupling.disengage()
        if master is not None and coupling.engaged:
            coupling.observe(master.energy_passed_J)

        tau = self._no_torque
        F_cs = self._no_force
        ramp = 0.0
        t_law = t_mbfc = self.clock()
        if state is SupervisorState.ENGAGED:
            ramp = sup.ramp(t_start)
            signals = PeerSignals(np.array(master.x), np.array(master.xdot),
                                  np.array(master.force))
            F_law = coupling.law_force(*self.half.split(x_s, xd_s, signals))
            F_cs = coupling.control(t_start, ramp * F_law, xd_s)
            F_d = sup.passivity_damping(F_cs, xd_s, F_e, xd_s)
            tau_d = J_task.T @ F_d
            t_law = self.clock()
            tau = tau_d if self.mbfc is None else self.mbfc.command(q, v, tau_d)
            t_mbfc = self.clock()
        elif state is SupervisorState.HOLD:
            tau = -self.config.supervisor.hold_damping * v

        torque_on = state in (SupervisorState.ENGAGED, SupervisorState.HOLD)
        if torque_on and not all_finite(tau):
            reason = (f"non-finite joint torque {tau.tolist()} (state {state.value}): the "
                      f"controller diverged; MBFC needs K_v*dt below the smallest eigenvalue "
                      f"of M(q) (kv={self.config.control.kv:g}, dt={self.dt:g} s)")
            hal.fault(reason)
            sup.fault(t_start, reason)
            tau = self._no_torque
            torque_on = False
        # The one clip: the HAL's, which returns what the actuators will apply (after their
        # quantization); gravity rides on top of the command and is taken off again.
        applied = self._no_torque
        written = False
        try:
            if torque_on and hal.state is LifecycleState.INACTIVE:
                hal.activate()
            if hal.state is LifecycleState.ACTIVE:
                if torque_on:
                    applied = hal.write(t_start, tau + g) - g
                    written = True
                else:
                    hal.deactivate()
        except (HalError, ValueError) as exc:
            self.hal_errors += 1
            hal.fault(f"write failed: {exc}")
            sup.fault(t_start, f"HAL write failed: {exc}")
        t_write = self.clock()
        # What went through the slave port: the applied torque less MBFC's velocity loop (the
        # model advances with it: anti-windup), or all of it without MBFC; nothing when the
        # coupling is off. Eq. 5 is accounted with that, in joint space (tau_d^T q' = F_d^T x').
        port_torque = self._no_torque
        if written and state is SupervisorState.ENGAGED:
            if self.mbfc is not None:
                self.mbfc.apply(applied, J_task.T @ F_e, self.dt)
                port_torque = self.mbfc.last_tau_d_effective
            else:
                port_torque = applied
        p_env = float(F_e @ xd_s)
        p_port = float(port_torque @ v)  # out of the coupling, into the slave 2-port
        sup.account(p_port - p_env, p_env)
        coupling.account_motion(port_torque, q)  # joint space: tau^T dq = F^T dx
        self.port_torque = port_torque
        tau = applied

        # publish
        now = self.clock()
        flags = Flags.TORQUE_ON if hal.state is LifecycleState.ACTIVE else Flags.NONE
        if sup.state is SupervisorState.FAULT:
            flags |= Flags.FAULT
        try:
            data = self.encoder.encode(
                self.seq, now, _MODE[sup.state], flags, self.peer.echo(now),
                tuple((x_s + self.offset).tolist()), tuple(xd_s.tolist()), tuple(F_e.tolist()),
                float(coupling.port.out), float(coupling.passed_J))
            self.link.publish_state(data)
        except MessageError as exc:  # our own state out of the wire limits: never send it
            logger.error("not publishing an invalid slave state: %s", exc)
        t_publish = self.clock()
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
                t_ns=t_deadline_ns, cycle=cycle, q=q, v=v, lateness_ns=lateness,
                compute_ns=t_publish - t_start,
                phase_ns=(t_read - t_start, t_law - t_read, t_mbfc - t_law, t_write - t_mbfc,
                          t_publish - t_write),
                state=STATE_CODES[sup.state], torque_on=hal.state is LifecycleState.ACTIVE,
                x=x_s, xdot=xd_s, F_e=F_e, F_cs=F_cs, tau=tau,
                peer_seq=-1 if master is None else master.seq, rtt_ns=rtt, oneway_ns=oneway,
                ramp=ramp, x_m=np.nan if master is None else np.array(master.x) - self.offset,
                F_e_true=np.nan if truth is None else truth.F_e_world,
                x_true=np.nan if truth is None else truth.tool_position,
                slave_port_J=sup.slave_port.net, environment_J=sup.environment_port.net,
                coupling_J=coupling.observed_J, coupling_pc_active=coupling.active,
                coupling_port_J=coupling.port.net, coupling_passed_J=coupling.passed_J,
                peer_passed_J=np.nan if master is None else master.energy_passed_J,
                passivity_active=sup.passivity_active, prev_step_ns=self._prev_step_ns,
            )
        self._prev_step_ns = self.clock() - t_start

    # -- status --------------------------------------------------------------------------------
    def status(self) -> dict:
        return {
            "side": "slave",
            "robot": self.config.robot,
            "law": self.config.law,
            "mbfc": self.config.mbfc,
            "cycles": self.cycles,
            "hal": {"state": self.hal.state.value, "fault": self.hal.fault_reason,
                    **self.hal.status_counters(), "errors": self.hal_errors},
            "supervisor": self.supervisor.status(),
            # the coupling 2-port's passivity at this side (common.passivity), and the
            # master's port of it as the newest master message reports it
            "coupling": self.coupling.status(),
            "master_port_J": None if self.peer.newest is None else {
                "passed": self.peer.newest.energy_passed_J,
                "out": self.peer.newest.energy_out_J},
            "messages": self.peer.counters(),
            "loop": self.loop_stats(),
            "phase_align": {"shifted_us": self.phase.shifted_ns / 1e3,
                            "lead_us": None if self.phase.lead_ns is None
                            else self.phase.lead_ns / 1e3,
                            "target_lead_us": None if self.phase.target_lead_ns is None
                            else self.phase.target_lead_ns / 1e3},
            "recording": None if self.recorder is None else self.recorder.counters(),
        }
