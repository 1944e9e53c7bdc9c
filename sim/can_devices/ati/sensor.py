"""An emulated ATI CAN F/T sensor (Net CAN OEM protocol) answering on a python-can bus.

It answers the requests of :mod:`common.can.ati` as the device does, on
``(base_id << 4) | opcode``: gauges and status (two frames), calibration matrix rows (three
frames each), serial number, active calibration, counts per unit, unit codes (N and N m) and
firmware version; reset and unknown opcodes get no answer. It never transmits on its own.

Behind it is a ``wrench_source()`` callable returning the true wrench ``[fx fy fz tx ty tz]``
in the sensor frame (N, N m). Each gauge request turns it into strain-gauge counts through the
inverse of the calibration matrix the emulator holds::

    gauges = round(inv(M) @ (wrench * [cpf, cpf, cpf, cpt, cpt, cpt])) + gauge_offsets

clipped to the signed 16-bit range. A gauge at a rail sets the saturation bit (an ASSUMED bit,
:data:`common.can.ati.STATUS_GAUGE_SATURATION`) and, like every error bit, the "any error" bit.
:meth:`AtiSensorEmulator.inject_status` adds status bits (e.g. a temperature error).

:func:`default_calibration` is a realistic, non-diagonal matrix: three radial beams at 120
degrees, each with a gauge for tangential bending (Fx, Fy, Tz) and one for vertical bending (Fz,
Tx, Ty), with a few percent of cross-talk; about 20 000 gauge counts at the rated load
(500 N in x/y, 900 N in z, 20 N m). Its entries are float32, exactly what the wire carries.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence

import can
import numpy as np

from common.can.ati import (
    GAUGE_MAX,
    GAUGE_MIN,
    OP_COUNTS_PER_UNIT,
    OP_FIRMWARE,
    OP_GAUGES_B,
    OP_MATRIX_A,
    OP_MATRIX_B,
    OP_MATRIX_C,
    OP_READ_GAUGES,
    OP_SERIAL,
    OP_SET_CALIBRATION,
    OP_UNIT_CODES,
    STATUS_ANY_ERROR,
    STATUS_GAUGE_SATURATION,
    encode_counts_per_unit,
    encode_gauge_frames,
    encode_matrix_row,
    encode_serial,
    encode_unit_codes,
    frame_id,
)
from sim.can_devices.threaded import ThreadedEmulator

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_COUNTS_PER_FORCE",
    "DEFAULT_COUNTS_PER_TORQUE",
    "default_calibration",
    "AtiSensorEmulator",
]

DEFAULT_COUNTS_PER_FORCE = 1_000_000  # F/T counts per N
DEFAULT_COUNTS_PER_TORQUE = 1_000_000  # F/T counts per N m
UNIT_CODE_NEWTON = 2
UNIT_CODE_NEWTON_METRE = 3


def default_calibration(counts_per_force: int = DEFAULT_COUNTS_PER_FORCE,
                        counts_per_torque: int = DEFAULT_COUNTS_PER_TORQUE) -> np.ndarray:
    """A (6, 6) matrix, gauge counts -> F/T counts, with float32 entries (module docstring)."""
    tangential, torsion = 40.0, 1000.0  # gauge counts per N (Fx, Fy), per N m (Tz)
    vertical, bending = 20.0, 1000.0  # gauge counts per N (Fz), per N m (Tx, Ty)
    S = np.zeros((6, 6))  # gauge counts per unit wrench
    for k in range(3):
        phi = 2.0 * math.pi * k / 3.0
        S[2 * k, [0, 1, 5]] = -math.sin(phi) * tangential, math.cos(phi) * tangential, torsion
        S[2 * k + 1, [2, 3, 4]] = vertical, math.sin(phi) * bending, -math.cos(phi) * bending
    column_scale = np.array([tangential, tangential, vertical, bending, bending, torsion])
    cross = np.array([[((3 * i + 5 * j) % 7 - 3) / 3.0 for j in range(6)] for i in range(6)])
    S = S + 0.03 * cross * column_scale
    counts = np.diag([counts_per_force] * 3 + [counts_per_torque] * 3).astype(float)
    return (counts @ np.linalg.inv(S)).astype(np.float32).astype(float)


class AtiSensorEmulator(ThreadedEmulator):
    """The sensor at ``base_id`` on ``bus`` (see the module docstring).

    Use :meth:`process` from the test's own loop or :meth:`start_thread` / :meth:`stop`.
    """

    def __init__(self, bus: can.BusABC, base_id: int,
                 wrench_source: Callable[[], Sequence[float]], *,
                 serial: str = "FT31415",
                 calibrations: Mapping[int, np.ndarray] | None = None,
                 counts_per_force: int = DEFAULT_COUNTS_PER_FORCE,
                 counts_per_torque: int = DEFAULT_COUNTS_PER_TORQUE,
                 gauge_offsets: Sequence[float] | None = None,
                 firmware: tuple[int, int, int] = (1, 0, 0)):
        self.bus = bus
        self.base_id = base_id
        self.wrench_source = wrench_source
        self.serial = serial
        if calibrations is None:
            calibrations = {0: default_calibration(counts_per_force, counts_per_torque)}
        # what the wire carries is float32
        self.calibrations = {i: np.asarray(m, dtype=np.float32).astype(float)
                             for i, m in calibrations.items()}
        self.active = min(self.calibrations)
        self.counts_per_force = counts_per_force
        self.counts_per_torque = counts_per_torque
        self.gauge_offsets = np.zeros(6) if gauge_offsets is None else np.asarray(gauge_offsets,
                                                                                  dtype=float)
        self.firmware = firmware
        self.injected_status = 0
        self.requests = 0  # requests on this sensor's ids
        self._ids = {frame_id(base_id, op): op for op in range(16)}
        self._to_gauges: tuple[tuple, np.ndarray] | None = None  # (for what, matrix)

    @property
    def matrix(self) -> np.ndarray:
        """The active calibration matrix (gauge counts -> F/T counts)."""
        return self.calibrations[self.active]

    def inject_status(self, bits: int) -> None:
        """OR ``bits`` into every status word from now on (0 clears)."""
        self.injected_status = int(bits) & 0xFFFF

    def gauges(self) -> tuple[tuple[int, ...], int]:
        """``(gauges g0..g5, status)`` for the present true wrench."""
        wrench = np.asarray(self.wrench_source(), dtype=float)
        key = (self.active, self.counts_per_force, self.counts_per_torque)
        if self._to_gauges is None or self._to_gauges[0] != key:
            # F/T counts = matrix @ gauges, so gauges = matrix^-1 @ (wrench * counts per unit)
            scale = np.array([self.counts_per_force] * 3 + [self.counts_per_torque] * 3,
                             dtype=float)
            self._to_gauges = (key, np.linalg.inv(self.matrix) * scale)
        raw = self._to_gauges[1] @ wrench + self.gauge_offsets
        rounded = np.rint(raw).tolist()
        if math.isfinite(sum(rounded)):  # as np.clip and astype(int), on six floats
            gauges = tuple(int(min(max(g, GAUGE_MIN), GAUGE_MAX)) for g in rounded)
        else:  # what numpy makes of a non-finite wrench, as it always has
            gauges = tuple(int(g) for g in np.clip(np.rint(raw), GAUGE_MIN,
                                                   GAUGE_MAX).astype(int))
        status = self.injected_status
        if any(g <= GAUGE_MIN or g >= GAUGE_MAX for g in gauges):
            status |= STATUS_GAUGE_SATURATION
        if status & ~STATUS_ANY_ERROR:
            status |= STATUS_ANY_ERROR
        return gauges, status

    # -- running -----------------------------------------------------------------------------------
    def thread_name(self) -> str:
        return f"ati-emulator-{self.base_id:#x}"

    def accepts(self, can_id: int) -> bool:
        return can_id in self._ids

    def handle(self, msg: can.Message) -> bool:
        """Answer one request as the device does; True if it was on this sensor's ids."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return False
        opcode = self._ids.get(msg.arbitration_id)
        if opcode is None:
            return False
        self.requests += 1
        data = bytes(msg.data[:msg.dlc])
        argument = data[0] if data else 0
        if opcode == OP_READ_GAUGES:
            gauges, status = self.gauges()
            first, second = encode_gauge_frames(status, gauges)
            self._send(OP_READ_GAUGES, first)
            self._send(OP_GAUGES_B, second)
        elif opcode == OP_MATRIX_A:
            if argument <= 5:
                for op, part in zip((OP_MATRIX_A, OP_MATRIX_B, OP_MATRIX_C),
                                    encode_matrix_row(self.matrix[argument]), strict=True):
                    self._send(op, part)
        elif opcode == OP_SERIAL:
            self._send(OP_SERIAL, encode_serial(self.serial))
        elif opcode == OP_SET_CALIBRATION:
            if argument in self.calibrations:
                self.active = argument
            self._send(OP_SET_CALIBRATION, bytes([self.active]))
        elif opcode == OP_COUNTS_PER_UNIT:
            self._send(OP_COUNTS_PER_UNIT,
                       encode_counts_per_unit(self.counts_per_force, self.counts_per_torque))
        elif opcode == OP_UNIT_CODES:
            self._send(OP_UNIT_CODES, encode_unit_codes(UNIT_CODE_NEWTON, UNIT_CODE_NEWTON_METRE))
        elif opcode == OP_FIRMWARE:
            major, minor, build = self.firmware
            self._send(OP_FIRMWARE, bytes([major, minor]) + build.to_bytes(2, "big"))
        # reset (0xC) and the response-only or unknown opcodes: no answer
        return True

    def _send(self, opcode: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id(self.base_id, opcode), data=data,
                                  is_extended_id=False))
