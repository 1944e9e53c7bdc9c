"""The CAN hardware description: strict validation and the bus-load arithmetic."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from common.can.busload import bus_loads, frame_bits
from common.can.hardware import HardwareConfigError, load_hardware, parse_hardware
from common.config import table_field

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "sim" / "hardware" / "paper_2dof.toml"


def paper_data() -> dict:
    return tomllib.loads(PAPER.read_text())


def test_shipped_paper_hardware_file_is_valid():
    hw = load_hardware(PAPER)
    assert [d.joint for d in hw.drives] == ["joint1", "joint2"]
    assert {d.protocol for d in hw.drives} == {"cia402"}
    assert hw.ft_sensor.protocol == "ati-can" and hw.ft_sensor.bus == "sensor"
    assert hw.drives[0].gear_ratio == 113.0


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["drives"][0].update(speed=3), r"drives\[0\]\.speed: unknown key"),
    (lambda d: d["drives"][1].pop("gear_ratio"), r"drives\[1\]\.gear_ratio: missing"),
    (lambda d: d["drives"][0].update(node_id=200), r"drives\[0\]\.node_id: impossible value"),
    (lambda d: d["drives"][0].update(direction=0), r"direction: impossible value"),
    (lambda d: d["drives"][0].update(bus="can7"), r"bus: impossible value 'can7'.*drives, "
                                                   r"sensor"),
    (lambda d: d["drives"][1].update(node_id=1), r"CAN id 0x081 on bus 'drives' is also used"),
    (lambda d: d["drives"][1].update(joint="joint1"), r"joint 'joint1' has two drives"),
    (lambda d: d["buses"]["drives"].update(bitrate=999), r"bitrate: impossible value 999"),
    (lambda d: d["drives"][0].update(gear_ratio="113"), r"gear_ratio: must be float"),
    (lambda d: d["drives"][0].update(protocol="ethercat"), r"protocol: impossible value"),
    (lambda d: d["drives"][0].pop("rated_torque"), r"rated_torque: missing\. Fix: .*CiA 402"),
    (lambda d: d["ft_sensor"].update(bus="drives"),  # base 0x20: ids 0x200.. = RPDO1 of node 1
     r"CAN id 0x201 on bus 'drives' is also used by drives\[0\]"),
    (lambda d: d["ft_sensor"].update(base_id=0x80), r"base_id: impossible value 128"),
    (lambda d: d["ft_sensor"].update(mounting_xyz=[0, 0]), r"mounting_xyz: must be three"),
    (lambda d: d.update(extra=1), r"extra: unknown key"),
])
def test_invalid_descriptions_name_the_key_and_the_fix(edit, message):
    data = paper_data()
    edit(data)
    with pytest.raises(HardwareConfigError, match=message) as info:
        parse_hardware(data, "robot.toml")
    assert str(info.value).startswith("robot.toml: ")
    assert "Fix: " in str(info.value)


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(HardwareConfigError, match="cannot read"):
        load_hardware(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[buses.x\n")
    with pytest.raises(HardwareConfigError, match="not valid TOML"):
        load_hardware(bad)


def test_frame_bits_closed_form():
    # 8-byte frame: 47 + 64 = 111 bits; worst case + floor((34 + 64 - 1) / 4) = 24 stuff bits
    assert frame_bits(8) == 111 and frame_bits(8, worst_case=True) == 135
    assert frame_bits(0) == 47 and frame_bits(0, worst_case=True) == 55
    with pytest.raises(ValueError):
        frame_bits(9)


def test_paper_robot_bus_load_both_ways():
    """At 1 kHz and 1 Mbit/s. Sensor on its own bus: the drives' bus is 58.5 % nominal and
    70.5 % worst case (just over the warning line), the sensor's 27.7 / 33.5 %. All on one
    bus: 86.2 % nominal, 104 % worst case: refused."""
    hw = load_hardware(PAPER)
    split = {b.bus: b for b in bus_loads(hw, 1000.0)}
    # SYNC 47 + 2 x (RPDO1 79 + TPDO1 95 + TPDO2 95) bits; worst case 55 + 2 x (95 + 115 + 115)
    assert split["drives"].nominal == pytest.approx(585 / 1000)
    assert split["drives"].worst_case == pytest.approx(705 / 1000)
    assert split["sensor"].nominal == pytest.approx(277 / 1000)
    assert split["drives"].verdict == "warn" and split["sensor"].verdict == "ok"
    data = paper_data()
    data["ft_sensor"].update(bus="drives", base_id=0x10)  # 0x100-0x10F: free on a 402 bus
    one = parse_hardware(data, "one-bus.toml")
    joint = {b.bus: b for b in bus_loads(one, 1000.0)}["drives"]
    assert joint.nominal == pytest.approx(862 / 1000)
    assert joint.worst_case == pytest.approx(1040 / 1000)
    assert joint.verdict == "refuse"
    assert {b.bus: b for b in bus_loads(one, 900.0)}["drives"].verdict == "warn"


def test_no_docstring_or_comment_calls_mode_10_csp():
    """0x6060 = 10 is cyclic synchronous torque (CST); CSP (position) is 8 (CiA 402)."""
    from common.can.cia402 import MODE_CYCLIC_SYNC_TORQUE

    assert MODE_CYCLIC_SYNC_TORQUE == 10
    for folder in ("common", "sim", "slave", "master", "deploy"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".toml", ".md", ".sh"):
                assert "CSP" not in path.read_text(), f"{path.relative_to(ROOT)} names CSP"
    for doc in ("README.md", "docs/can.md"):
        assert "CSP" not in (ROOT / doc).read_text(), doc


@pytest.mark.parametrize("keep_rated", [True, False])
def test_torque_constant_is_refused_at_validation(keep_rated):
    """Accepted and then refused at configure, before: now refused where it is read, with the
    fix (rated_torque, the scale CiA 402 defines the per-mille torques in)."""
    data = paper_data()
    data["drives"][0]["torque_constant"] = 0.05
    if not keep_rated:
        data["drives"][0].pop("rated_torque")
    with pytest.raises(HardwareConfigError,
                       match=r"drives\[0\]\.torque_constant: not supported\. Fix: give "
                             r"rated_torque instead.*0x6076"):
        parse_hardware(data, "robot.toml")


def test_velocity_unit_key():
    """0x606C's unit: counts/s by default, rpm or si by the file; anything else, or the key on
    an MIT motor, is refused with the fix."""
    assert {d.velocity_unit for d in load_hardware(PAPER).drives} == {"counts/s"}
    data = paper_data()
    data["drives"][0]["velocity_unit"] = "rpm"
    data["drives"][1]["velocity_unit"] = "si"
    assert [d.velocity_unit for d in parse_hardware(data).drives] == ["rpm", "si"]
    data["drives"][0]["velocity_unit"] = "rad/s"
    with pytest.raises(HardwareConfigError,
                       match=r"drives\[0\]\.velocity_unit: impossible value 'rad/s'\. Fix: .*"
                             r"\"counts/s\", \"rpm\", \"si\""):
        parse_hardware(data, "robot.toml")
    data["drives"][0].update(velocity_unit="rpm", protocol="mit", model="AK80-9")
    del data["drives"][0]["rated_torque"], data["drives"][0]["encoder_counts"]
    with pytest.raises(HardwareConfigError, match=r"drives\[0\]\.velocity_unit: unknown key\. "
                                                   r"Fix: remove it"):
        parse_hardware(data, "robot.toml")


def test_one_error_of_each_kind_for_every_can_protocol():
    """One set of device errors for every protocol (``common.can.errors``), each a HAL error,
    and one configuration error for the project: a bad hardware file and bad Zenoh settings
    are both ``common.config.ConfigError``."""
    from common import transport
    from common.can import ati, cia402, errors, mit
    from common.can.hardware import HardwareConfigError
    from common.config import ConfigError
    from common.hal import HalError

    assert cia402.DeviceAbsentError is mit.DeviceAbsentError is ati.DeviceAbsentError \
        is errors.DeviceAbsentError
    assert mit.DeviceProtocolError is ati.DeviceProtocolError is errors.DeviceProtocolError
    for error in (errors.DeviceAbsentError, errors.DeviceProtocolError,
                  errors.DriveConfigurationError, errors.DriveStateError):
        assert issubclass(error, HalError)
    assert transport.ConfigError is ConfigError
    assert issubclass(HardwareConfigError, ConfigError)
    assert issubclass(transport.EndpointError, ConfigError)


@dataclass(frozen=True, kw_only=True)
class Wheel:
    name: str = field(default="", metadata={"not_a_key": True})  # the table's own name
    radius: float = table_field(check=lambda r: r > 0, fix="m, > 0")
    spokes: int = table_field(12)


@dataclass(frozen=True, kw_only=True)
class Cart:
    wheels: tuple[Wheel, ...] = table_field()
    spare: dict[str, Wheel] = table_field({})


def test_the_typed_loader_reads_arrays_of_tables_and_names_the_key():
    """common.config.load_table: the project's typed loader, extended to arrays of tables
    (tuple[Table, ...]) and tables by name (dict[str, Table]), with the key path, the value
    and the fix in every refusal."""
    from common.config import ConfigError, load_table

    cart = load_table(Cart, {"wheels": [{"radius": 1}, {"radius": 0.5, "spokes": 6}],
                             "spare": {"front": {"radius": 2.0}}})
    assert cart.wheels == (Wheel(radius=1.0), Wheel(radius=0.5, spokes=6))
    assert cart.spare["front"] == Wheel(name="front", radius=2.0)
    for data, message in [
        ({"wheels": [{"radius": 1}, {"radius": -1}]},
         r"^wheels\[1\]\.radius: impossible value -1\. Fix: m, > 0$"),
        ({"wheels": [{"radius": 1, "rim": 3}]}, r"^wheels\[0\]\.rim: unknown key\. Fix: remove it"),
        ({"wheels": [{}]}, r"^wheels\[0\]\.radius: missing\. Fix: add radius"),
        ({"wheels": [{"radius": "big"}]}, r"^wheels\[0\]\.radius: must be float, got 'big'"),
        ({"wheels": {"radius": 1}}, r"^wheels: must be a list"),
        ({}, r"^wheels: missing\. Fix: "),
    ]:
        with pytest.raises(ConfigError, match=message):
            load_table(Cart, data)


def test_an_unknown_sensor_protocol_names_the_available_ones():
    data = paper_data()
    data["ft_sensor"]["protocol"] = "optoforce"
    with pytest.raises(HardwareConfigError, match=r"ft_sensor\.protocol: impossible value "
                                                   r"'optoforce'\. Fix: one of ati-can"):
        parse_hardware(data, "robot.toml")
