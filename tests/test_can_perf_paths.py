"""The CAN HAL's per-cycle shortcuts give what the general code gives.

The cycle (``bench/can_hal.py``) takes each device's sample as plain values
(``joint_sample``, ``wrench_sample``), decodes the statusword by a table, computes the wrench
without numpy and reuses constant frames. Each is checked here against the code it stands in
for: the CiA 402 state coding written out from the standard, numpy's matrix product, the
device's ``reading()``, freshly built frames.
"""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from test_can_cia402 import Rig
from test_can_damiao import Lockstep
from test_can_mit import AK80_9, reply_frame

from common.can.ati import gauges_to_wrench
from common.can.ati.codec import wrench_from_gauges
from common.can.cia402 import Cia402Drive, PowerState, heartbeat_frame, statusword_to_state
from common.can.cia402.state import NmtState
from common.can.hal import rotation_rpy, wrench_sensor_to_tool
from common.can.hardware import load_hardware
from common.can.mit import MitDrive, MitDriveConfig

# CiA 402 "state coding": (mask, value) of the statusword for each state, from the standard
CIA402_STATE_CODING = [
    (0x004F, 0x0000, PowerState.NOT_READY_TO_SWITCH_ON),
    (0x004F, 0x0040, PowerState.SWITCH_ON_DISABLED),
    (0x006F, 0x0021, PowerState.READY_TO_SWITCH_ON),
    (0x006F, 0x0023, PowerState.SWITCHED_ON),
    (0x006F, 0x0027, PowerState.OPERATION_ENABLED),
    (0x006F, 0x0007, PowerState.QUICK_STOP_ACTIVE),
    (0x004F, 0x000F, PowerState.FAULT_REACTION_ACTIVE),
    (0x004F, 0x0008, PowerState.FAULT),
]


def test_every_statusword_decodes_as_the_state_coding_says():
    for statusword in range(0x10000):
        matches = [state for mask, value, state in CIA402_STATE_CODING
                   if statusword & mask == value]
        assert len(matches) <= 1  # the coding is unambiguous
        expected = matches[0] if matches else PowerState.UNKNOWN
        assert statusword_to_state(statusword) is expected, hex(statusword)


def test_the_plain_float_wrench_is_numpys_matrix_product():
    rng = np.random.default_rng(12)
    for _ in range(200):
        matrix = rng.normal(scale=50.0, size=(6, 6))
        gauges = rng.integers(-32768, 32768, size=6)
        bias = rng.normal(scale=300.0, size=6)
        cpf, cpt = rng.uniform(100.0, 5e6, size=2)
        scale = np.array([cpf, cpf, cpf, cpt, cpt, cpt])
        expected = (matrix @ (gauges - bias)) / scale
        rows = matrix.tolist()
        got = wrench_from_gauges(gauges.tolist(), rows, scale.tolist(), bias.tolist())
        assert np.allclose(got, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
        assert np.allclose(gauges_to_wrench(gauges, matrix, cpf, cpt, bias), expected,
                           rtol=1e-12, atol=1e-12 * np.abs(expected).max())
        unbiased = (matrix @ gauges) / scale
        assert np.allclose(wrench_from_gauges(gauges.tolist(), rows, scale.tolist()), unbiased,
                           rtol=1e-12, atol=1e-12 * np.abs(unbiased).max())


def test_the_wrench_moved_to_the_tool_frame_keeps_its_closed_form():
    rng = np.random.default_rng(3)
    for _ in range(50):
        R = rotation_rpy(rng.uniform(-math.pi, math.pi, size=3))
        p = rng.normal(size=3)
        wrench = rng.normal(scale=20.0, size=6)
        got = wrench_sensor_to_tool(wrench, R, p)
        force = R @ wrench[:3]
        assert isinstance(got, np.ndarray) and got.shape == (6,)
        assert np.allclose(got[:3], force, rtol=0, atol=1e-12)
        assert np.allclose(got[3:], R @ wrench[3:] + np.cross(p, force), rtol=0, atol=1e-12)


def test_cia402_joint_sample_is_the_reading_with_its_bookkeeping():
    rig = Rig()
    try:
        check_cia402_joint_sample(rig)
    finally:
        rig.close()


def exchange(rig: Rig, torque_joint_Nm: float) -> None:
    """:meth:`Rig.cycle` without its ``reading()``: RPDO1, SYNC, the TPDOs taken."""
    for msg in rig.drive.command_frames(torque_joint_Nm):
        rig.host_bus.send(msg)
    while (msg := rig.host_bus.recv(0.0)) is not None:
        rig.drive.on_frame(msg)
    rig.host_bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    rig.drive.sync_sent()
    while not rig.drive.sample_ready:
        msg = rig.host_bus.recv(2.0)
        assert msg is not None, "no TPDO1 + TPDO2 within 2 s"
        rig.drive.on_frame(msg)


def check_cia402_joint_sample(rig: Rig) -> None:
    rig.drive.configure()
    rig.enable()
    for torque in (0.5, -1.0, 2.0):
        exchange(rig, torque)
        assert rig.drive.sample_ready
        fresh, position, velocity = rig.drive.joint_sample()
        assert fresh and not rig.drive.sample_ready  # the flags are cleared, as reading() does
        after = rig.drive.reading()
        assert not after.fresh
        assert (after.position_rad, after.velocity_rad_s) == (position, velocity)
        reading = rig.cycle(torque)  # reading() first, then the sample is no longer fresh
        assert reading.fresh
        assert rig.drive.joint_sample() == (False, reading.position_rad, reading.velocity_rad_s)


def test_damiao_joint_sample_is_the_reading():
    rig = Lockstep()
    try:
        rig.configure()
        rig.exchange(rig.drive.enable())
        for torque in (0.3, -0.2):
            rig.exchange(rig.drive.command_frames(torque))
            r = rig.drive.reading()
            assert r.fresh
            assert rig.drive.joint_sample() == (r.fresh, r.position_rad, r.velocity_rad_s)
    finally:
        rig.close()


def test_mit_joint_sample_is_the_reading():
    class NoBus:
        def send(self, msg):
            raise AssertionError("nothing may be sent")

    drive = MitDrive(MitDriveConfig(joint="j", can_id=4, model="AK80-9", gear_ratio=3.0,
                                    direction=-1, torque_limit=5.0), NoBus())
    fresh, position, _ = drive.joint_sample()
    assert not fresh and math.isnan(position)
    for p, v in ((1.0, 0.5), (-2.0, -1.5)):
        assert drive.on_frame(reply_frame(AK80_9, 4, p, velocity=v))
        r = drive.reading()
        assert drive.joint_sample() == (r.fresh, r.position_rad, r.velocity_rad_s)
        assert r.fresh and r.position_rad == pytest.approx(-p / 3.0, abs=1e-3)


def test_the_constant_cycle_frames_are_the_frames_built_fresh():
    hw = load_hardware("sim/hardware/paper_2dof.toml")

    def wire(msg: can.Message):
        return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc,
                bytes(msg.data))

    heartbeat = heartbeat_frame(hw.heartbeat.node_id, NmtState.OPERATIONAL)
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    for _ in range(2):  # the second time from the frames built once
        assert [wire(m) for m in Cia402Drive.bus_cycle_frames(hw, False)] == [wire(sync)]
        assert [wire(m) for m in Cia402Drive.bus_cycle_frames(hw, True)] == [
            wire(heartbeat), wire(sync)]
    assert wire(heartbeat) == (0x700 + hw.heartbeat.node_id, False, False, 1, b"\x05")
