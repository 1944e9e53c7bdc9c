"""Clip once, account what was applied: ``Hal.write`` returns what the actuators will apply,
MBFC's model and the supervisor's energy take that, and the slave port's energy is the work
the actuators really did."""

from __future__ import annotations

import dataclasses
import time

import can
import numpy as np
import pytest
from test_can_hal import PAPER, rig, teardown

from common.can.cia402 import decode_rpdo1, permille_to_joint_torque
from common.can.hal import CanMasterHal
from common.can.hardware import DeadmanInput, LeaderConfig
from common.config import NodeConfig
from common.hal import Hal, HalReading, LifecycleState
from common.mbfc import ModelBasedForceController
from common.model import load
from sim.config import ExperimentConfig, FrictionConfig, NetworkConfig
from sim.hal import SimMasterHal, SimSlaveHal
from sim.lockstep import Lockstep


class QuantizingHal(Hal):
    """A backend whose actuators apply torque in steps of ``step`` N m."""

    def __init__(self, step: float, limit: float):
        super().__init__(n=2, torque_limit=np.full(2, limit))
        self.step = step
        self.received: list[np.ndarray] = []

    def _on_deactivate(self) -> None:
        pass

    def _read(self, t_ns: int) -> HalReading:
        z = np.zeros(2)
        return HalReading(t_ns, t_ns, z, z, np.zeros(6), self.state)

    def _write(self, t_ns: int, tau: np.ndarray) -> np.ndarray:
        self.received.append(tau)
        return np.round(tau / self.step) * self.step


def test_write_clips_once_and_returns_what_the_backend_applies():
    hal = QuantizingHal(step=0.1, limit=1.0)
    hal.configure()
    hal.activate()
    applied = hal.write(0, np.array([0.26, -3.0]))
    assert hal.received[-1].tolist() == [0.26, -1.0]  # the one clip, before the backend
    assert applied.tolist() == pytest.approx([0.3, -1.0])  # what the actuators make of it
    assert hal.counters.clipped_commands == 1


def test_cia402_hal_returns_the_per_mille_torque_the_drives_apply():
    host, hal, plant, dbus, hbus = rig()
    try:
        hal.configure()
        hal.activate()
        hal.read(0)
        applied = hal.write(0, np.array([0.1234567, -0.0421]))
        for drive, value in zip(hal.drives, applied, strict=True):
            c = drive.config
            assert value == drive.applied_torque_joint_Nm
            permille = round(1000.0 * value / (c.direction * c.gear_ratio * c.rated_torque))
            assert value == permille_to_joint_torque(c, permille)  # a whole per-mille torque
        assert not np.array_equal(applied, [0.1234567, -0.0421])  # rounding did happen
        assert np.abs(applied - [0.1234567, -0.0421]).max() <= max(
            0.5e-3 * d.config.gear_ratio * d.config.rated_torque for d in hal.drives)
    finally:
        teardown(host, hal, dbus, hbus)


def _wire_torques(sniffer: can.BusABC, drives) -> np.ndarray:
    """The joint torques of the newest RPDO1 of each drive that went on the bus, decoded from
    the frames themselves."""
    permille = {}
    msg = sniffer.recv(0.0)
    while msg is not None:
        if 0x201 <= msg.arbitration_id <= 0x27F:  # RPDO1 of node 1..127
            permille[msg.arbitration_id] = decode_rpdo1(bytes(msg.data))[1]
        msg = sniffer.recv(0.0)
    return np.array([permille_to_joint_torque(d.config, permille[0x200 + d.config.node_id])
                     for d in drives]), permille


def test_cia402_hal_returns_the_torque_on_the_wire_after_per_mille_quantization():
    """Joint limit 12 N m, gear 113, rated torque 0.25 N m, direction -1: 12 N m is -424.8 per
    mille, clipped to the -424 that fits the limit, which is 11.978 N m -- reported as such,
    not as the 12.0 asked for (nor as the clipped 12.0)."""
    drives = tuple(dataclasses.replace(d, rated_torque=0.25, direction=-1) for d in PAPER.drives)
    host, hal, plant, dbus, hbus = rig(hw=dataclasses.replace(PAPER, drives=drives))
    sniffer = can.Bus(interface="virtual", channel=hbus["drives"].channel_id)
    try:
        hal.configure()
        hal.activate()
        hal.read(0)
        while sniffer.recv(0.0) is not None:  # drain the enabling cycles
            pass
        applied = hal.write(0, np.array([12.0, -12.0]))
        time.sleep(0.05)
        wire, permille = _wire_torques(sniffer, hal.drives)
        assert permille == {0x201: -424, 0x202: 424}
        assert applied.tolist() == wire.tolist()  # exactly the frames' torques
        assert applied == pytest.approx([11.978, -11.978], abs=1e-12)
    finally:
        sniffer.shutdown()
        teardown(host, hal, dbus, hbus)


def test_leader_arm_returns_the_handle_force_of_the_joint_torques_applied():
    """A handle force whose J^T F exceeds the joints' 12 N m limit: the leader's ``write``
    returns the force the clipped, quantized joint torques on the wire make (J^T F_applied =
    tau_wire), not the force asked for, so the F_cm the master reports is what was applied."""
    hw = dataclasses.replace(PAPER, ft_sensor=None, buses={"drives": PAPER.buses["drives"]},
                             leader=LeaderConfig(robot="paper_2dof", force_limit=1000.0,
                                                 deadman=DeadmanInput("joint1", 16, True)))
    host, _, plant, dbus, hbus = rig(hw=hw)
    master = CanMasterHal(NodeConfig(), hw, buses=hbus, reply_timeout_s=0.02)
    sniffer = can.Bus(interface="virtual", channel=hbus["drives"].channel_id)
    try:
        master.configure()
        master.activate()
        master.read(0)
        while sniffer.recv(0.0) is not None:
            pass
        asked = np.array([150.0, -90.0])
        J_T = master._J_task.T
        assert np.abs(J_T @ asked).max() > 12.0  # the joint limit binds
        applied = master.write(1, asked)
        time.sleep(0.05)
        wire, _ = _wire_torques(sniffer, master.joints.drives)
        assert np.abs(wire).max() <= 12.0 and np.any(np.abs(wire) > 11.9)
        np.testing.assert_allclose(J_T @ applied, wire, rtol=0, atol=1e-9)
        assert np.abs(applied - asked).max() > 1.0
        assert master.counters.clipped_commands == 0  # force_limit did not clip: the joints did
    finally:
        sniffer.shutdown()
        master.cleanup()
        host.stop()
        for bus in [*dbus.values(), *hbus.values()]:
            bus.shutdown()


def test_mbfc_command_and_apply_is_step_with_the_clip_outside():
    """The split used by the node (command, the HAL's clip, apply) is exactly ``step`` with
    the controller's own clip: the same torque and the same model state, cycle by cycle."""
    model = load("paper_2dof")
    limit = np.array([0.4, 0.2])
    inside = ModelBasedForceController(model.clone(), epsilon=0.01, kv=30.0, torque_limit=limit)
    outside = ModelBasedForceController(model.clone(), epsilon=0.01, kv=30.0)
    rng = np.random.default_rng(0)
    q, v = np.array([0.1, 1.6]), np.zeros(2)
    for _ in range(200):
        tau_d = rng.normal(0.0, 0.5, 2)
        tau_e = rng.normal(0.0, 0.05, 2)
        a = inside.step(q, v, tau_d, tau_e, 1e-3)
        b = np.clip(outside.command(q, v, tau_d), -limit, limit)
        outside.apply(b, tau_e, 1e-3)
        assert np.array_equal(a, b)
        assert np.array_equal(inside.model_velocity, outside.model_velocity)
        assert np.array_equal(inside.last_tau_d_effective, outside.last_tau_d_effective)
        v = v + 1e-3 * rng.normal(0.0, 1.0, 2)
        q = q + 1e-3 * v


class CoarseSlaveHal(SimSlaveHal):
    """The simulated slave with actuators that apply torque in steps of 0.02 N m."""

    STEP = 0.02

    def _write(self, t_ns: int, tau: np.ndarray) -> np.ndarray:
        self.asked = tau  # the clipped command
        applied = np.round(tau / self.STEP) * self.STEP
        super()._write(t_ns, applied)
        return applied


@pytest.mark.parametrize("mbfc", [False, True])
def test_the_slave_port_is_accounted_with_the_torque_the_actuators_applied(mbfc):
    """Through the shipped nodes in lockstep, with coarse actuators: each cycle the torque the
    slave node puts through its port (and integrates, eq. 5) is the torque the plant's
    actuators really delivered (ground truth) less MBFC's velocity loop -- not the command.
    Without MBFC, the port's work is therefore exactly the actuators' work on the joints."""
    world = ExperimentConfig()
    world = dataclasses.replace(
        world, network=NetworkConfig(delay_ms=0.5),
        slave=dataclasses.replace(world.slave, friction=FrictionConfig(
            coulomb=(0.2, 0.1), stiction=(0.2, 0.1), viscous=(0.05, 0.05))))
    node = NodeConfig(law="position-position", mbfc=mbfc)
    slave_hal = CoarseSlaveHal(node, environment="foam", seed=1, world=world)
    pair = Lockstep(node, slave_hal, SimMasterHal(node, world=world), world.network, 2)
    pair.start()
    try:
        while not pair.slave_engaged:
            pair.step()
        truth = slave_hal.truth
        port_work = 0.0
        differed = 0
        work_start = truth.energy_actuator
        for _ in range(1500):
            q_before = truth.q.copy()
            pair.step()
            truth = slave_hal.truth
            assert pair.slave_engaged and slave_hal.state is LifecycleState.ACTIVE
            delivered = truth.tau_applied  # gravity is zero for the planar arm
            tau_c = pair.slave.mbfc.last_tau_c if mbfc else 0.0
            np.testing.assert_array_equal(pair.slave.port_torque, delivered - tau_c)
            asked = pair.slave.mbfc.last_tau_d_effective if mbfc else None
            if mbfc:
                np.testing.assert_array_equal(asked, delivered - tau_c)  # model: applied
            port_work += float(pair.slave.port_torque @ (truth.q - q_before))
            differed += int(np.any(slave_hal.asked != delivered))
        actuator_work = truth.energy_actuator - work_start
        assert differed > 1000  # the command was not what the actuators applied
        if not mbfc:
            assert port_work == pytest.approx(actuator_work, rel=1e-9, abs=1e-12)
        assert slave_hal.counters.writes > 1500
    finally:
        pair.close()


class CoarseMasterHal(SimMasterHal):
    """The simulated master with a device that applies force in steps of 0.05 N."""

    STEP = 0.05

    def _read(self, t_ns: int) -> HalReading:
        reading = super()._read(t_ns)
        self.v_read = reading.v
        self.x_read = reading.q
        return reading

    def _write(self, t_ns: int, tau: np.ndarray) -> np.ndarray:
        self.asked = tau
        applied = np.round(tau / self.STEP) * self.STEP
        super()._write(t_ns, applied)
        return applied


def test_the_master_port_is_accounted_with_the_force_the_device_applied():
    """The master node integrates its port of the coupling, ``int -F_cm^T dx_m`` (with
    ``F_h = -F_cm`` also the operator port), with ``F_cm`` as the device applied it (after its
    quantization) over each period and the measured displacement, and sends that force to the
    slave."""
    world = ExperimentConfig()
    node = NodeConfig(law="four-channel", mbfc=True)
    master_hal = CoarseMasterHal(node, world=world)
    pair = Lockstep(node, SimSlaveHal(node, environment="foam", seed=1, world=world),
                    master_hal, world.network, 3)
    pair.start()
    try:
        while pair.master.mode.name != "ENGAGED":
            pair.step()
        pair.step()
        expected = pair.master.coupling.port.net
        differed = 0
        for _ in range(1000):
            applied, x_before = master_hal.applied_force.copy(), master_hal.x_read.copy()
            pair.step()
            # the work of the force the device held over the period, on the measured motion
            expected += -float(applied @ (master_hal.x_read - x_before))
            differed += int(np.any(master_hal.asked != master_hal.applied_force))
        assert pair.master.coupling.port.net == pytest.approx(expected, rel=1e-9, abs=1e-12)
        assert differed > 500
        sent = pair.slave.peer.newest  # the master's message the slave took last
        assert all(abs(f / CoarseMasterHal.STEP - round(f / CoarseMasterHal.STEP)) < 1e-9
                   for f in sent.force)  # the applied force went out, not the command
    finally:
        pair.close()
