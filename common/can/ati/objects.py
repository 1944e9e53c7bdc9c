"""ATI CAN F/T protocol tables: opcodes, status bits, units, frame layouts (every assumption of
the package docstring is defined here, once).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from common.can.hardware import FtSensorConfig as SensorTable
from common.config import table_field

__all__ = [
    "AtiTable",
    "BASE_ID_MAX",
    "FORCE_UNITS",
    "GAUGE_MAX",
    "GAUGE_MIN",
    "OP_COUNTS_PER_UNIT",
    "OP_FIRMWARE",
    "OP_GAUGES_B",
    "OP_MATRIX_A",
    "OP_MATRIX_B",
    "OP_MATRIX_C",
    "OP_READ_GAUGES",
    "OP_RESET",
    "OP_SERIAL",
    "OP_SET_CALIBRATION",
    "OP_UNIT_CODES",
    "REQUEST_PAD",
    "STATUS_ANY_ERROR",
    "STATUS_BITS",
    "STATUS_GAUGE_SATURATION",
    "TORQUE_UNITS",
]


# -- protocol constants (every assumption of the module docstring is here, once) ---------------

OP_READ_GAUGES = 0x0  # request; also the first gauge response (status, g0, g2, g4)
OP_GAUGES_B = 0x1  # second gauge response (g1, g3, g5)
OP_MATRIX_A = 0x2  # request (row); also the response with columns 0, 1
OP_MATRIX_B = 0x3  # response, columns 2, 3
OP_MATRIX_C = 0x4  # response, columns 4, 5
OP_SERIAL = 0x5
OP_SET_CALIBRATION = 0x6
OP_COUNTS_PER_UNIT = 0x7
OP_UNIT_CODES = 0x8
OP_RESET = 0xC
OP_FIRMWARE = 0xF

REQUEST_PAD = b"\x00"  # ASSUMED: data of a request without argument
BASE_ID_MAX = 0x7F  # 7-bit base id

STATUS_BITS: dict[int, str] = {
    0: "watchdog reset",
    1: "DAC/ADC check too high",
    2: "DAC/ADC check too low",
    3: "artificial analog ground out of range",
    4: "supply voltage too high",
    5: "supply voltage too low",
    6: "bad active calibration",
    7: "EEPROM failure",
    8: "configuration invalid",
    9: "gauge saturated",  # ASSUMED (reserved in the sources), see STATUS_GAUGE_SATURATION
    11: "sensor temperature too high",
    12: "sensor temperature too low",
    14: "CAN bus error",
    15: "any error",
}
STATUS_GAUGE_SATURATION = 1 << 9  # ASSUMED
STATUS_ANY_ERROR = 1 << 15

GAUGE_MIN = -32768  # a gauge at either rail is saturated
GAUGE_MAX = 32767

#: unit code -> (name, SI per unit): N per force unit, N m per torque unit.
FORCE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf", 4.4482216152605),
    2: ("N", 1.0),
    3: ("klbf", 4448.2216152605),
    4: ("kN", 1000.0),
    5: ("kgf", 9.80665),
    6: ("gf", 0.00980665),
}
TORQUE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf in", 4.4482216152605 * 0.0254),
    2: ("lbf ft", 4.4482216152605 * 0.3048),
    3: ("N m", 1.0),
    4: ("N mm", 0.001),
    5: ("kgf cm", 9.80665 * 0.01),
    6: ("kN m", 1000.0),
}

_GAUGE_A = struct.Struct(">Hhhh")  # status, g0, g2, g4
_GAUGE_B = struct.Struct(">hhh")  # g1, g3, g5
_FLOAT_PAIR = struct.Struct(">ff")
_COUNTS = struct.Struct(">II")
_FIRMWARE = struct.Struct(">BBH")


@dataclass(frozen=True, kw_only=True)
class AtiTable(SensorTable):
    """The ``[ft_sensor]`` table with ``protocol = "ati-can"``: the mounting and these."""

    base_id: int = table_field(check=lambda b: 0 <= b <= BASE_ID_MAX, fix=(
        "the 7-bit base id 0..0x7F (frames on base*16 .. base*16+15)"))
    calibration: int = table_field(0, check=lambda c: 0 <= c <= 15, fix=(
        "calibration index 0..15"))  # read from the device at start-up
