"""ATI F/T sensor over CAN (Net CAN OEM / CAN OEM protocol): codec and driver.

The sensor answers requests; it never transmits on its own. Every frame, request or response,
uses the standard 11-bit id ``(base_id << 4) | opcode``: a 7-bit base id (set on the device)
and a 4-bit opcode. Multi-byte values are big-endian; gauges are signed 16-bit, the calibration
matrix IEEE-754 single precision, the counts per unit unsigned 32-bit.

======  ==========================  =========================================================
opcode  request (data)              response(s) (opcode: data)
======  ==========================  =========================================================
0x0     read gauges                 0x0: status u16, g0, g2, g4 (8 bytes);
                                    0x1: g1, g3, g5 (6 bytes)
0x2     read matrix row (row 0..5)  0x2: M[row,0], M[row,1]; 0x3: M[row,2], M[row,3];
                                    0x4: M[row,4], M[row,5]   (float32 pairs, 8 bytes each)
0x5     read serial number          0x5: 8 ASCII bytes, NUL padded
0x6     set active calibration (i)  0x6: the active calibration index (1 byte)
0x7     read counts per unit        0x7: counts per force u32, counts per torque u32
0x8     read unit codes             0x8: force unit code, torque unit code (1 byte each)
0xC     reset                       none
0xF     read firmware version       0xF: major, minor, build u16
======  ==========================  =========================================================

Rows of the matrix are Fx, Fy, Fz, Tx, Ty, Tz; columns gauges 0..5. The wrench in the sensor
frame, in the calibration's units, is::

    wrench = (M @ (gauges - bias)) / [cpf, cpf, cpf, cpt, cpt, cpt]

and :class:`AtiFtSensor` scales counts per unit to counts per N and per N m with the unit codes
(force 1 lbf, 2 N, 3 klbf, 4 kN, 5 kgf, 6 gf; torque 1 lbf in, 2 lbf ft, 3 N m, 4 N mm,
5 kgf cm, 6 kN m), so readings are SI.

Status word bits: 0 watchdog reset, 1 DAC/ADC check too high, 2 DAC/ADC check too low,
3 artificial analog ground out of range, 4 supply voltage too high, 5 supply voltage too low,
6 bad active calibration, 7 EEPROM failure, 8 configuration invalid, 11 sensor temperature too
high, 12 sensor temperature too low, 14 CAN bus error, 15 any error; 9, 10 and 13 reserved.

Sources: the opcode table, byte order, frame split and status bits agree in four public drivers
of this sensor (the ROS package ati_netcanoem_ft_driver, griloHBG/ati-netcanoem-cpp citing ATI
document 9610-05-1030, KITrobotics/ati_force_torque, and the hal_ati_ft_mini45 Python driver);
the unit codes are those of the ATI Net F/T manual. ATI's own CAN manual was not available.
What could not be confirmed, and is ASSUMED here (each defined once, in the constants below):

- ``REQUEST_PAD``: a request without an argument carries one 0x00 data byte (one public driver
  sends none, one sends a zero byte; the sensor is expected to ignore it either way).
- ``STATUS_GAUGE_SATURATION``: no source names a saturation bit. This module takes reserved
  bit 9 as "gauge saturated", which the emulator sets, and *also* treats any gauge at the
  16-bit rails (``GAUGE_MIN``/``GAUGE_MAX``) as saturated, which holds on a real sensor whatever
  its status bits mean.
- The sensor has no bias command in this protocol: :meth:`AtiFtSensor.tare` is a software bias
  (the mean of N fresh gauge samples, subtracted before the matrix, as ATI's own software does).
"""

from __future__ import annotations

from common.can.ati import codec, driver, objects
from common.can.ati.codec import *  # noqa: F403 - the package re-exports its modules
from common.can.ati.driver import *  # noqa: F403 - the package re-exports its modules
from common.can.ati.objects import *  # noqa: F403 - the package re-exports its modules
from common.can.errors import DeviceAbsentError, DeviceProtocolError

# each module declares its names once, in its own __all__
__all__ = [
    *objects.__all__,
    *codec.__all__,
    *driver.__all__,
    "DeviceAbsentError",
    "DeviceProtocolError",
]
