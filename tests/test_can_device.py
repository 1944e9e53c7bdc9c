"""The CAN HAL's drive contract (common.can.device): every protocol is a CyclicDrive found by
name in one registry, builds itself from its hardware-file table, and the HAL asks it, never
its type, what to do (SYNC, torque-off confirmation, frames once off)."""

from __future__ import annotations

import pytest

from common.can import cia402, device, mit
from common.can.errors import DeviceProtocolError


def test_the_built_in_protocols_are_drives_of_the_contract():
    assert device.drive_protocol("cia402") is cia402.Cia402Drive
    assert device.drive_protocol("mit") is mit.MitDrive
    for cls in (cia402.Cia402Drive, mit.MitDrive):
        assert issubclass(cls, device.CyclicDrive)
        assert not getattr(cls, "__abstractmethods__", set())  # every method of it is there
    assert cia402.Cia402Drive.uses_sync and not mit.MitDrive.uses_sync


def test_an_unknown_or_foreign_protocol_is_refused_by_name(monkeypatch):
    with pytest.raises(DeviceProtocolError, match="unknown drive protocol 'ethercat'.*cia402"):
        device.drive_protocol("ethercat")
    monkeypatch.setitem(device.DRIVE_PROTOCOLS, "bogus", "common.can.ati:AtiFtSensor")
    with pytest.raises(DeviceProtocolError, match="is not a common.can.device.CyclicDrive"):
        device.drive_protocol("bogus")
    monkeypatch.setitem(device.DRIVE_PROTOCOLS, "gone", "no_such_module:Drive")
    with pytest.raises(DeviceProtocolError, match="'gone' is not available"):
        device.drive_protocol("gone")


def test_the_hal_knows_no_protocol():
    """``common/can/hal.py`` builds, runs and stops drives through the contract only: no
    protocol name, type test or attribute probe of a drive."""
    from pathlib import Path

    source = (Path(__file__).resolve().parents[1] / "common" / "can" / "hal.py").read_text()
    for probe in ('protocol == "', "isinstance(drive", "getattr(drive", "hasattr(d",
                  "Cia402Drive(", "MitDrive("):
        assert probe not in source, probe


def test_the_ft_sensor_is_a_cyclic_sensor_found_by_name(monkeypatch):
    from common.can import ati

    assert device.sensor_protocol("ati-can") is ati.AtiFtSensor
    assert issubclass(ati.AtiFtSensor, device.CyclicSensor)
    assert not getattr(ati.AtiFtSensor, "__abstractmethods__", set())
    with pytest.raises(DeviceProtocolError, match="unknown sensor protocol 'optoforce'.*ati-can"):
        device.sensor_protocol("optoforce")
    monkeypatch.setitem(device.SENSOR_PROTOCOLS, "drive", "common.can.mit:MitDrive")
    with pytest.raises(DeviceProtocolError, match="is not a common.can.device.CyclicSensor"):
        device.sensor_protocol("drive")


def _code_names(path) -> tuple[set[str], set[str]]:
    """(imported modules, string constants that are not docstrings) of a Python file."""
    import ast

    tree = ast.parse(path.read_text())
    docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                  if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef)
                  and node.body and isinstance(node.body[0], ast.Expr)
                  and isinstance(node.body[0].value, ast.Constant)}
    imports, strings = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            imports.add(node.module)
        elif isinstance(node, ast.Import):
            imports |= {alias.name for alias in node.names}
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and id(node) not in docstrings:
            strings.add(node.value)
    return imports, strings


@pytest.mark.parametrize("module", ["hal.py", "hardware.py", "busload.py"])
def test_the_hal_the_hardware_file_and_the_bus_load_ask_the_devices(module):
    """None of them imports a protocol package or names a protocol in its code: the device
    classes say their keys, ids, frames and cycle (common.can.device)."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "common" / "can" / module
    imports, strings = _code_names(path)
    for protocol in ("cia402", "mit", "ati"):
        assert not any(m.startswith(f"common.can.{protocol}") for m in imports), imports
    assert not strings & {"cia402", "mit", "ati-can"}, strings & {"cia402", "mit", "ati-can"}


def test_every_device_class_describes_itself_for_the_hardware_file():
    """Table, ids and frames per cycle come from the class; the bus load of the shipped file
    is the sum of what its devices say (SYNC once per bus, then each device)."""
    from pathlib import Path

    from common.can.busload import bus_loads
    from common.can.hardware import device_class, load_hardware

    hw = load_hardware(Path(__file__).resolve().parents[1] / "sim/hardware/paper_2dof.toml")
    d0, d1 = hw.drives
    assert device_class(d0) is cia402.Cia402Drive and type(d0) is cia402.Cia402Table
    assert cia402.Cia402Drive.can_ids(d0, hw) == {0x081, 0x181, 0x201, 0x281, 0x581, 0x601,
                                                  0x701}
    frames = {b.bus: b.frames_per_cycle for b in bus_loads(hw)}
    assert frames["drives"] == (("SYNC", 0), ("joint1 RPDO1", 4), ("joint1 TPDO1", 6),
                                ("joint1 TPDO2", 6), ("joint2 RPDO1", 4), ("joint2 TPDO1", 6),
                                ("joint2 TPDO2", 6))
    assert frames["sensor"] == (("F/T request", 1), ("F/T response 1", 8),
                                ("F/T response 2", 8))
