"""The CAN HAL against the emulated devices, in one process over python-can ``virtual``."""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from pathlib import Path

import can
import numpy as np
import pytest

from common.can.cia402 import PowerState
from common.can.hal import CanSlaveHal
from common.can.hardware import DeadmanInput, HeartbeatConfig, load_hardware
from common.config import NodeConfig
from common.hal import HalError, LifecycleState
from common.model import load
from sim.can_devices.host import CanDeviceHost, virtual_bus_pair
from sim.config import FrictionConfig, SlaveConfig, WallConfig
from sim.faulty_bus import FaultyBus
from sim.hal import SimSlaveHal
from sim.plant import SlavePlant

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = load_hardware(ROOT / "sim" / "hardware" / "paper_2dof.toml")
# The tests' loops run the emulators in this process and are not real time: on a shared machine
# they may stall for more than the shipped 50 ms heartbeat consumer time, so they use 1 s. The
# watchdog tests (test_can_shutdown.py) keep the shipped value.
PAPER = dataclasses.replace(SHIPPED, heartbeat=HeartbeatConfig(consumer_time_ms=1000))
_channels = itertools.count()
NO_FRICTION = FrictionConfig(coulomb=(0.0, 0.0), stiction=(0.0, 0.0), viscous=(0.1, 0.1))


VCAN = ("vcan0", "vcan1")  # deploy/can/setup-can.sh --vcan; setup-can.sh --vcan vcan1
HAVE_VCAN = all(Path(f"/sys/class/net/{name}").exists() for name in VCAN)
# every test that takes ``kind`` runs over python-can ``virtual`` and, where the kernel has
# them, over SocketCAN vcan0 (drives) and vcan1 (sensor: its ids 0x200.. would meet RPDO1)
KINDS = pytest.mark.parametrize("kind", [
    "virtual", pytest.param("vcan", marks=pytest.mark.skipif(
        not HAVE_VCAN, reason="no SocketCAN vcan0 and vcan1 on this kernel "
        "(deploy/can/setup-can.sh --vcan, and --vcan vcan1)"))])


def rig(hw=PAPER, wall=None, hal_bus_wrapper=None, kind="virtual", **hal_kwargs):
    """Emulated devices on fresh buses, and a CAN HAL on the same channels: python-can
    ``virtual`` channels of their own, or SocketCAN vcan0 / vcan1 (``kind="vcan"``)."""
    if kind == "vcan":
        assert len(hw.buses) <= len(VCAN), "one vcan interface per bus"
        channels = {name: VCAN[i] for i, name in enumerate(hw.buses)}
        device_buses = {n: can.Bus(interface="socketcan", channel=c) for n, c in channels.items()}
        hal_buses = {n: can.Bus(interface="socketcan", channel=c) for n, c in channels.items()}
    else:
        device_buses, hal_buses = virtual_bus_pair(hw, f"canhal-{next(_channels)}")
    if hal_bus_wrapper is not None:
        hal_buses = {n: hal_bus_wrapper(b) for n, b in hal_buses.items()}
    model = load("paper_2dof")
    config = SlaveConfig(friction=NO_FRICTION)
    plant = SlavePlant(model.clone(), config, wall or WallConfig(present=False), 1e-3,
                       np.random.default_rng(0))
    host = CanDeviceHost(hw, device_buses, plant, model.joint_names).start_thread()
    hal = CanSlaveHal(NodeConfig(), hw, buses=hal_buses, reply_timeout_s=0.1, **hal_kwargs)
    return host, hal, plant, device_buses, hal_buses


def faulty_wrapper():
    """A bus wrapper for ``rig`` that keeps the FaultyBus it made, to inject faults later."""
    made: list[FaultyBus] = []

    def wrap(bus):
        made.append(FaultyBus(bus))
        return made[-1]

    return wrap, made


def teardown(host, hal, device_buses, hal_buses):
    try:
        if hal.state is not LifecycleState.UNCONFIGURED:
            hal.cleanup()
    finally:
        host.stop()
        for bus in [*device_buses.values(), *hal_buses.values()]:
            bus.shutdown()


@KINDS
def test_can_hal_closes_the_loop_like_the_sim_hal(kind):
    """Same torque profile through CAN and through the sim HAL: the same motion, up to the
    drives' one-cycle torque delay (CST applies a command at the next SYNC) and quantization."""
    host, hal, plant, dbus, hbus = rig(kind=kind)
    try:
        hal.configure()
        hal.activate()
        sim = SimSlaveHal(NodeConfig(), {"slave": {"friction": {
            "coulomb": [0.0, 0.0], "stiction": [0.0, 0.0], "viscous": [0.1, 0.1]}}},
            environment="free")
        sim.configure()
        sim.activate()
        q_can, q_sim = [], []
        for k in range(400):
            tau = np.array([0.3 * np.sin(6 * k * 1e-3), -0.2])
            r = hal.read(k)
            q_can.append(r.q.copy())
            hal.write(k, tau)
            s = sim.read(k)
            q_sim.append(s.q.copy())
            sim.write(k, tau)
        assert hal.state is LifecycleState.ACTIVE and hal.missed_replies <= 2
        q_can, q_sim = np.array(q_can), np.array(q_sim)
        moved = np.abs(q_sim[-1] - q_sim[0]).max()
        assert moved > 0.05  # rad
        # CAN lags the sim by one cycle: compare q_can[k] with q_sim[k - 1]
        err = np.abs(q_can[10:] - q_sim[9:-1]).max()
        assert err < 0.02 * moved, (err, moved)
    finally:
        teardown(host, hal, dbus, hbus)


def test_absent_device_is_named_and_no_torque_is_enabled():
    hw = dataclasses.replace(PAPER, drives=(PAPER.drives[0], dataclasses.replace(
        PAPER.drives[1], node_id=9)))
    device_buses, hal_buses = virtual_bus_pair(hw, f"canhal-{next(_channels)}")
    model = load("paper_2dof")
    plant = SlavePlant(model.clone(), SlaveConfig(), WallConfig(present=False), 1e-3,
                       np.random.default_rng(0))
    host = CanDeviceHost(PAPER, device_buses, plant, model.joint_names).start_thread()
    hal = CanSlaveHal(NodeConfig(), hw, buses=hal_buses, configure_timeout_s=0.5)
    try:
        t0 = time.monotonic()
        with pytest.raises(HalError, match=r"node 9 \(joint2\)"):
            hal.configure()
        assert time.monotonic() - t0 < 3.0
        assert hal.state is LifecycleState.UNCONFIGURED
        assert np.all(host.joint_torque == 0.0)
    finally:
        teardown(host, hal, device_buses, hal_buses)


@KINDS
def test_drive_fault_turns_the_hal_fault_and_torque_off(kind):
    host, hal, plant, dbus, hbus = rig(kind=kind)
    try:
        hal.configure()
        hal.activate()
        for k in range(20):
            hal.read(k)
            hal.write(k, np.array([0.5, 0.5]))
        drive_emulator = host._emulators["drives"][1][1]
        drive_emulator.inject_fault(0x2310)
        for k in range(20, 40):
            hal.read(k)
            if hal.state is LifecycleState.FAULT:
                break
            hal.write(k, np.array([0.5, 0.5]))
        assert hal.state is LifecycleState.FAULT
        assert "joint2" in hal.fault_reason and "2310" in hal.fault_reason.upper()
        with pytest.raises(HalError):
            hal.write(0, np.array([0.5, 0.5]))
    finally:
        teardown(host, hal, dbus, hbus)


@KINDS
def test_missing_replies_raise_a_fault_after_the_limit_and_garbage_is_counted(kind):
    wrap, faulty = faulty_wrapper()
    host, hal, plant, dbus, hbus = rig(hal_bus_wrapper=wrap, miss_limit=3, kind=kind)
    try:
        hal.configure()
        hal.activate()
        # a frame no device of this robot uses, from another node on the bus
        dbus["drives"].send(can.Message(arbitration_id=0x555, data=b"\x01\x02",
                                        is_extended_id=False))
        for k in range(5):
            hal.read(k)
            hal.write(k, np.zeros(2))
        assert hal.unclaimed_frames >= 1
        for bus in faulty:
            bus.drop = 1.0  # the cable is cut: nothing comes back
        for k in range(5, 12):
            hal.read(k)
            if hal.state is LifecycleState.FAULT:
                break
            hal.write(k, np.zeros(2))
        assert hal.state is LifecycleState.FAULT
        assert "no reply for 3 cycles" in hal.fault_reason
        counters = hal.status_counters()  # what the slave's status key carries
        assert counters["missed_replies"] >= 3 and counters["unclaimed_frames"] >= 1
    finally:
        teardown(host, hal, dbus, hbus)


@KINDS
def test_bus_off_is_counted_then_a_fault(kind):
    wrap, faulty = faulty_wrapper()
    host, hal, plant, dbus, hbus = rig(hal_bus_wrapper=wrap, bus_error_limit=4, kind=kind)
    try:
        hal.configure()
        hal.activate()
        for bus in faulty:
            bus.bus_off()
        for k in range(10):
            hal.read(k)
            if hal.state is LifecycleState.FAULT:
                break
            hal.write(k, np.zeros(2))
        assert hal.state is LifecycleState.FAULT
        assert hal.send_errors >= 4 and "send failed" in hal.fault_reason
    finally:
        teardown(host, hal, dbus, hbus)


@KINDS
def test_error_frames_are_counted_and_a_run_of_them_is_a_fault(kind):
    """Error frames (bus errors) are counted; one bad cycle is not a fault, ``bus_error_limit``
    cycles in a row with error frames are, and torque goes off."""
    wrap, faulty = faulty_wrapper()
    host, hal, plant, dbus, hbus = rig(hal_bus_wrapper=wrap, bus_error_limit=3, kind=kind)
    try:
        hal.configure()
        hal.activate()
        faulty[0].error_frames(5)  # a burst within one cycle
        hal.read(0)
        hal.write(0, np.zeros(2))
        for k in range(1, 5):  # clean cycles
            hal.read(k)
            hal.write(k, np.zeros(2))
        assert hal.state is LifecycleState.ACTIVE and hal.error_frames == 5
        for k in range(5, 10):
            faulty[0].error_frames(1)
            hal.read(k)
            if hal.state is LifecycleState.FAULT:
                break
            hal.write(k, np.zeros(2))
        assert hal.state is LifecycleState.FAULT and k == 7  # the third such cycle in a row
        assert "error frames in 3 cycles in a row" in hal.fault_reason
        assert all(d.applied_torque_joint_Nm == 0.0 for d in hal.drives)
    finally:
        teardown(host, hal, dbus, hbus)


@KINDS
def test_sensor_reports_the_plant_contact_force(kind):
    """Push the arm into a wall through the drives: the ATI emulator reports the plant's
    contact force, and the HAL hands it over in the tool frame."""
    host, hal, plant, dbus, hbus = rig(kind=kind, wall=WallConfig(distance=0.0, stiffness=2e4,
                                                       damping=200.0))
    try:
        hal.configure()
        hal.activate()
        model = load("paper_2dof")
        for k in range(1500):
            r = hal.read(k)
            J = model.jacobian(r.q)
            hal.write(k, J[:3].T @ np.array([-3.0, 0.0, 0.0]))
        r = hal.read(2000)
        R = model.tool_rotation(r.q)
        F_world = R @ r.wrench_sensor[:3]
        true = plant.truth.F_e_world
        assert true[0] == pytest.approx(-3.0, rel=0.05)
        # the plant's sensor bias is (0.15, -0.10, 0.05) N in the sensor frame, untared here
        assert np.abs(F_world - true).max() < 0.4
    finally:
        teardown(host, hal, dbus, hbus)


def test_impact_experiment_through_can_reproduces_the_direct_plant():
    """Section 5's position-position + MBFC impact on aluminum, lockstep, with the slave read and
    commanded through the CAN HAL and the emulated drives and sensor: the same result as
    commanding the plant directly, up to the drives' quantization and one-cycle delay."""
    from sim.config import load_config
    from sim.experiments import RunSpec, run_one

    config = dataclasses.replace(load_config(), duration=3.0)
    spec = RunSpec("position-position", True, "aluminum")
    direct = run_one(config, spec, "sim").metrics
    via_can = run_one(config, spec, "can").metrics
    assert via_can["contact_stable"] and direct["contact_stable"]
    assert via_can["force_tracking_ratio"] == pytest.approx(1.0, abs=0.02)
    assert via_can["force_tracking_ratio"] == pytest.approx(direct["force_tracking_ratio"],
                                                            abs=0.01)
    assert via_can["rms_position_error_mm"] == pytest.approx(direct["rms_position_error_mm"],
                                                             rel=0.05)
    assert abs(via_can["free_space_operator_force_N"]) < 0.1


def test_the_can_lockstep_is_deterministic():
    """The emulators step the plant on their own thread; the runner reads ground truth only
    once that period has run (``EmulatedCanSlave.settle``), so two runs are identical."""
    from sim.config import load_config
    from sim.experiments import RunSpec, json_safe, run_one

    config = dataclasses.replace(load_config(), duration=1.8)  # contact at about 1.2 s
    spec = RunSpec("four-channel", True, "aluminum")
    a, b = run_one(config, spec, "can"), run_one(config, spec, "can")
    assert json_safe(a.metrics) == json_safe(b.metrics)  # NaN-free: null for NaN
    for name, values in a.traces.items():
        np.testing.assert_array_equal(values, b.traces[name], err_msg=name)


def test_a_bus_that_cannot_be_opened_is_a_clear_hal_error():
    """No such interface here (no AF_CAN, or no such device): a HalError naming the bus."""
    hw = dataclasses.replace(PAPER, buses={n: dataclasses.replace(b, channel="nosuchcan9")
                                           for n, b in PAPER.buses.items()})
    hal = CanSlaveHal(NodeConfig(), hw)
    with pytest.raises(HalError, match=r"cannot open bus 'drives' \(socketcan nosuchcan9\)"):
        hal.configure()
    assert hal.state is LifecycleState.UNCONFIGURED


def test_leader_arm_master_reads_the_handle_and_pushes_through_j_transpose():
    """``python -m master --hal can``: a leader arm (here the paper's arm on two CiA 402 drives)
    reports its tool position as the handle and turns a handle force into J^T F."""
    from common.can.hal import CanMasterHal
    from common.can.hardware import LeaderConfig

    hw = dataclasses.replace(PAPER, ft_sensor=None, buses={"drives": PAPER.buses["drives"]},
                             leader=LeaderConfig(robot="paper_2dof", force_limit=5.0,
                                                 deadman=DeadmanInput("joint1", 16, True)))
    host, _, plant, dbus, hbus = rig(hw=hw)
    master = CanMasterHal(NodeConfig(), hw, buses=hbus, reply_timeout_s=0.02)
    try:
        master.configure()
        master.activate()
        r = master.read(0)
        np.testing.assert_allclose(r.q, plant.truth.tool_position[:2], atol=1e-4)
        x0 = r.q.copy()
        F = np.array([-3.0, 0.0])  # the handle pushes along -x
        for k in range(1, 300):
            r = master.read(k)
            master.write(k, F)
        J = load("paper_2dof").jacobian(plant.q)[:2]
        np.testing.assert_allclose(host.joint_torque, J.T @ F, atol=0.05)  # per-mille quanta
        assert r.q[0] < x0[0] - 0.005  # the handle moved along -x
        # clipped at force_limit, and returned as the drives will apply it: the handle force
        # their per-mille joint torques make (J^T F = tau), within a quantum of the 5 N
        applied = master.write(999, np.array([50.0, 0.0]))
        tau = np.array([d.applied_torque_joint_Nm for d in master.joints.drives])
        np.testing.assert_allclose(master._J_task.T @ applied, tau, rtol=0, atol=1e-12)
        assert applied[0] == pytest.approx(5.0, abs=0.01) and applied[0] != 5.0
    finally:
        master.cleanup()
        host.stop()
        for bus in [*dbus.values(), *hbus.values()]:
            bus.shutdown()


def test_device_host_runs_each_period_once_after_the_commands_or_at_the_next_sync():
    """The plant advances once per SYNC period: as soon as every drive has its next command
    (so the physics runs while the controller waits), else at the next SYNC. Frames are
    handed to the host by hand here, so the order is exact."""
    import threading

    device_buses, hal_buses = virtual_bus_pair(PAPER, f"canhost-{next(_channels)}")
    model = load("paper_2dof")
    plant = SlavePlant(model.clone(), SlaveConfig(friction=NO_FRICTION),
                       WallConfig(present=False), 1e-3, np.random.default_rng(0))
    host = CanDeviceHost(PAPER, device_buses, plant, model.joint_names)
    stop = threading.Event()
    serving = threading.Thread(target=host.run, args=(stop,), daemon=True)
    serving.start()
    hal = CanSlaveHal(NodeConfig(), PAPER, buses=hal_buses, reply_timeout_s=0.1)
    try:
        hal.configure()
        hal.activate()
        stop.set()
        serving.join(5.0)
        assert not serving.is_alive()
        for bus in device_buses.values():  # what the serving thread left unread
            while bus.recv(0.0) is not None:
                pass
        sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)

        def commands(torques):
            return [m for drive, t in zip(hal.drives, torques, strict=True)
                    for m in drive.command_frames(t)]

        for msg in commands([0.0, 0.0]):  # the commands of activation's last SYNC
            host.handle("drives", msg)
        steps, t = host.steps, plant.t
        host.handle("drives", sync)
        assert host.steps == steps  # the replies go out first; the period waits for commands
        first, second = commands([1.0, -0.5])
        host.handle("drives", first)
        assert host.steps == steps
        host.handle("drives", second)
        assert host.steps == steps + 1 and plant.t == pytest.approx(t + 1e-3)
        host.handle("drives", sync)  # this period's commands never come ...
        assert host.steps == steps + 1
        host.handle("drives", sync)  # ... so it runs at the next SYNC, before the drives see it
        assert host.steps == steps + 2 and plant.t == pytest.approx(t + 2e-3)
        for msg in commands([0.0, 0.0]):
            host.handle("drives", msg)
        assert host.steps == steps + 3
    finally:
        stop.set()
        host.start_thread()  # the devices answer again: cleanup confirms them off by SDO
        hal.cleanup()
        host.stop()
        for bus in [*device_buses.values(), *hal_buses.values()]:
            bus.shutdown()


@pytest.mark.parametrize("xyz, rpy, wrench_sensor, wrench_tool", [
    # 10 N along x at a sensor 0.1 m up the tool's z: 1 N m about the tool's y
    ((0, 0, 0.1), (0, 0, 0), (10, 0, 0, 0, 0, 0), (10, 0, 0, 0, 1.0, 0)),
    # the same sensor turned 90 degrees about z: its x is the tool's y, so -1 N m about x
    ((0, 0, 0.1), (0, 0, math.pi / 2), (10, 0, 0, 0, 0, 0), (0, 10, 0, -1.0, 0, 0)),
    # 20 N pushing down the tool's -z at the tool point (0.05, 0, 0.1), the sensor at (0, 0,
    # 0.1) upside down (roll pi): it reads +20 N on its z and (r - p) x f = (0, 1, 0) N m in
    # tool axes, (0, -1, 0) in its own; about the tool origin that is r x f = (0, 1, 0) N m
    ((0, 0, 0.1), (math.pi, 0, 0), (0, 0, 20, 0, -1.0, 0), (0, 0, -20, 0, 1.0, 0)),
])
def test_mounting_moves_the_wrench_to_the_tool_frame_closed_form(xyz, rpy, wrench_sensor,
                                                                 wrench_tool):
    from common.can.hal import rotation_rpy, wrench_sensor_to_tool

    got = wrench_sensor_to_tool(wrench_sensor, rotation_rpy(rpy), np.array(xyz, dtype=float))
    np.testing.assert_allclose(got, wrench_tool, rtol=0, atol=1e-12)


def test_can_hal_applies_the_sensor_offset_to_the_torque():
    """``mounting_xyz`` was parsed and never used: a force at an offset sensor now gives the
    tool frame its lever-arm torque, end to end through the ATI frames."""
    ft = dataclasses.replace(PAPER.ft_sensor, mounting_xyz=(0.0, 0.0, 0.1),
                             mounting_rpy=(0.0, 0.0, math.pi / 2))
    host, hal, plant, dbus, hbus = rig(hw=dataclasses.replace(PAPER, ft_sensor=ft))
    host.ft_sensor.wrench_source = lambda: [10.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # sensor frame
    try:
        hal.configure()
        r = hal.read(0)
        np.testing.assert_allclose(r.wrench_sensor, [0, 10, 0, -1.0, 0, 0], rtol=0, atol=0.05)
    finally:
        teardown(host, hal, dbus, hbus)


def test_sim_and_can_hals_report_the_wrench_in_the_same_frame():
    """``HalReading.wrench_sensor`` is in the tool frame for both backends: given the same
    wrench at the tool (what the plant's sensor, modelled at the tool frame, measures), the sim
    HAL and the CAN HAL with a sensor mounted turned and offset (its emulator measuring that
    wrench in its own axes, about its own origin) report the same thing, the frame the slave
    node takes it in (it rotates the force by R_world_tool)."""
    wrench_tool = np.array([3.0, -2.0, 5.0, 0.1, -0.2, 0.05])
    sim_hal = SimSlaveHal(NodeConfig())
    sim_hal.configure()
    sim_hal.plant.sensor_wrench = lambda: wrench_tool.copy()
    from_sim = sim_hal.read(0).wrench_sensor
    np.testing.assert_array_equal(from_sim, wrench_tool)

    ft = dataclasses.replace(PAPER.ft_sensor, mounting_xyz=(0.01, -0.02, 0.05),
                             mounting_rpy=(0.3, -0.2, 1.1))
    host, hal, plant, dbus, hbus = rig(hw=dataclasses.replace(PAPER, ft_sensor=ft))
    plant.sensor_wrench = lambda: wrench_tool.copy()
    try:
        hal.configure()
        from_can = hal.read(0).wrench_sensor
        np.testing.assert_allclose(from_can, from_sim, rtol=0, atol=0.03)  # gauge quanta
    finally:
        teardown(host, hal, dbus, hbus)


@pytest.mark.parametrize("unit", ["counts/s", "rpm", "si"])
def test_joint_velocity_in_the_drives_velocity_unit(unit):
    """0x606C in counts/s, in rpm (0x60A9 = 0x00B44700) or in the unit 0x60A9 names (the
    emulated "si" drive: 0xFDB44700, 0.001 rpm): the HAL's joint velocity is the plant's."""
    drives = tuple(dataclasses.replace(d, velocity_unit=unit) for d in PAPER.drives)
    host, hal, plant, dbus, hbus = rig(hw=dataclasses.replace(PAPER, drives=drives))
    try:
        hal.configure()
        hal.activate()
        for k in range(200):
            r = hal.read(k)
            hal.write(k, np.array([2.0, -1.0]))
        r = hal.read(200)
        assert np.abs(r.v).min() > 0.3  # moving
        # rpm is the coarsest: 1 rpm of the motor is 2 pi / 60 / 113 = 0.00093 rad/s of the joint
        np.testing.assert_allclose(r.v, host.plant.v, rtol=0, atol=1e-3)
        assert [d.velocity_units_per_rps for d in hal.drives] == [
            {"counts/s": 4096.0, "rpm": 60.0, "si": pytest.approx(60_000.0)}[unit]] * 2
    finally:
        teardown(host, hal, dbus, hbus)


@pytest.mark.parametrize("file_unit, drive_unit, message", [
    ("rpm", "si", r"0x60A9 SI unit velocity = 0xFDB44700 \(10\^-3 revolution/minute\), not "
                  r"rpm.*velocity_unit = \"si\""),
    ("si", "counts/s", r"reading 0x60A9 \(SI unit velocity\) for velocity_unit 'si' refused"),
])
def test_a_velocity_unit_the_drive_contradicts_is_refused_at_configure(file_unit, drive_unit,
                                                                        message):
    """The file says rpm and the drive's 0x60A9 says 0.001 rpm; or "si" and the drive has no
    0x60A9: configure refuses, naming the drive and the object, and no drive is enabled."""
    def with_unit(unit):
        return dataclasses.replace(PAPER, drives=tuple(
            dataclasses.replace(d, velocity_unit=unit) for d in PAPER.drives))

    device_buses, hal_buses = virtual_bus_pair(PAPER, f"canhal-{next(_channels)}")
    model = load("paper_2dof")
    plant = SlavePlant(model.clone(), SlaveConfig(friction=NO_FRICTION),
                       WallConfig(present=False), 1e-3, np.random.default_rng(0))
    host = CanDeviceHost(with_unit(drive_unit), device_buses, plant,
                         model.joint_names).start_thread()
    hal = CanSlaveHal(NodeConfig(), with_unit(file_unit), buses=hal_buses, reply_timeout_s=0.1)
    try:
        with pytest.raises(HalError, match=r"node 1 \(joint1\): " + message):
            hal.configure()
        assert hal.state is LifecycleState.UNCONFIGURED
        assert all(d.power_state is not PowerState.OPERATION_ENABLED
                   for d in host.drives_by_joint.values())
    finally:
        teardown(host, hal, device_buses, hal_buses)
