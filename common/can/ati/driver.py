"""The ATI F/T sensor driver (package docstring for the protocol).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import can
import numpy as np

from common.can.ati.codec import (
    decode_counts_per_unit,
    decode_matrix_row,
    decode_serial,
    decode_unit_codes,
    frame_id,
    gauge_request,
    is_saturated,
    matrix_row_request,
    request,
    set_calibration_request,
    status_errors,
    wrench_from_gauges,
)
from common.can.ati.objects import (
    _GAUGE_A,
    _GAUGE_B,
    BASE_ID_MAX,
    FORCE_UNITS,
    OP_COUNTS_PER_UNIT,
    OP_GAUGES_B,
    OP_MATRIX_A,
    OP_MATRIX_B,
    OP_MATRIX_C,
    OP_READ_GAUGES,
    OP_SERIAL,
    OP_SET_CALIBRATION,
    OP_UNIT_CODES,
    STATUS_GAUGE_SATURATION,
    TORQUE_UNITS,
    AtiTable,
)
from common.can.device import CyclicSensor
from common.can.errors import DeviceAbsentError, DeviceProtocolError
from common.hal import HalError

logger = logging.getLogger(__name__)

__all__ = [
    "AtiCounters",
    "AtiFtSensor",
    "FtReading",
    "FtSensorConfig",
]


# -- driver ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FtSensorConfig:
    """One ATI CAN F/T sensor. The mounting (sensor frame in the tool frame) is not here."""

    base_id: int  # the sensor's 7-bit base id (0..0x7F); frames use (base_id << 4) | opcode
    calibration_index: int = 0  # the device calibration to activate and read (0..15)
    name: str = "ft_sensor"  # for messages

    def __post_init__(self):
        if not 0 <= self.base_id <= BASE_ID_MAX:
            raise ValueError(f"{self.name}: ATI base id must be 0..0x{BASE_ID_MAX:02X} (7 bits; "
                             f"CAN ids are base_id << 4 | opcode), got 0x{self.base_id:X}")
        if not 0 <= self.calibration_index <= 15:
            raise ValueError(f"{self.name}: calibration_index must be 0..15")


@dataclass(frozen=True)
class FtReading:
    """The newest complete sample: the wrench in the sensor frame and the status.

    ``fresh`` is True when both gauge responses arrived after the last :meth:`request_frames`.
    Before the first sample the wrench is NaN.
    """

    wrench_sensor: np.ndarray  # (6,) [fx fy fz tx ty tz] in the sensor frame (N, N m), tared
    status: int  # the sensor's status word
    fresh: bool
    saturated: bool = False


@dataclass
class AtiCounters:
    samples: int = 0  # complete gauge samples
    bad_frames: int = 0  # frames on this sensor's ids that were malformed or unexpected
    unpaired_frames: int = 0  # a second gauge response without a first one

    def to_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class AtiFtSensor(CyclicSensor):
    """The ATI CAN F/T sensor on an injected bus (see the module docstring for the protocol).

    :meth:`configure` reads the bus itself (once, before the loop). In the loop, send
    :meth:`request_frames`, read the bus until the deadline and hand every frame to
    :meth:`on_frame`; :meth:`reading` is then the sample of this cycle (``fresh``) or the last
    one.
    """

    Table = AtiTable
    emulator = "sim.can_devices.ati:emulator_from_hardware"

    @classmethod
    def can_ids(cls, table: AtiTable, hw) -> set[int]:
        """Requests and responses on ``(base_id << 4) | opcode``: 16 ids."""
        first = frame_id(table.base_id, 0)
        return set(range(first, first + 0x10))

    @classmethod
    def frames_per_cycle(cls, table: AtiTable, hw) -> list[tuple[str, int]]:
        """The 1-byte strain-gauge request and its two responses."""
        return [("F/T request", 1), ("F/T response 1", 8), ("F/T response 2", 8)]

    @classmethod
    def from_hardware(cls, table: AtiTable, hw, bus: can.BusABC, network,
                      watchdog: bool) -> AtiFtSensor:
        """The sensor of the hardware file's ``[ft_sensor]`` (the HAL applies the mounting)."""
        return cls(FtSensorConfig(base_id=table.base_id, calibration_index=table.calibration),
                   bus)

    def __init__(self, config: FtSensorConfig, bus: can.BusABC):
        self.config = config
        self.bus = bus
        self.counters = AtiCounters()
        self.serial_number: str | None = None
        self.calibration_matrix: np.ndarray | None = None  # (6, 6) gauge -> F/T counts
        self.counts_per_force: int | None = None  # per force unit of the calibration
        self.counts_per_torque: int | None = None  # per torque unit of the calibration
        self.force_unit: str | None = None
        self.torque_unit: str | None = None
        self._cpf_si = self._cpt_si = math.nan  # F/T counts per N, per N m
        # the calibration as plain floats, for every sample (wrench_from_gauges)
        self._matrix_rows: list[list[float]] = []
        self._per_unit: tuple[float, ...] = ()
        self._ids = {frame_id(config.base_id, op): op for op in range(16)}
        self._gauge_request = gauge_request(config.base_id)  # the same frame every cycle
        self._bias: tuple[float, ...] = (0.0,) * 6
        self._pending_a: tuple[int, int, int, int] | None = None  # status, g0, g2, g4
        self._gauges: tuple[int, ...] | None = None
        self._status = 0
        self._saturated = False  # of the newest sample (is_saturated)
        self._wrench: list[float] = [math.nan] * 6
        self._fresh = False
        self._tare_wanted = 0
        self._tare_sum = np.zeros(6)
        self._tare_count = 0

    def __repr__(self) -> str:
        return f"AtiFtSensor({self.config.name!r}, base_id=0x{self.config.base_id:02X})"

    @property
    def _who(self) -> str:
        b = self.config.base_id
        return (f"ATI F/T sensor {self.config.name!r} base id 0x{b:02X} "
                f"(CAN ids 0x{b << 4:03X}..0x{(b << 4) | 0xF:03X})")

    # -- configuration ---------------------------------------------------------------------------
    def configure(self, timeout_s: float = 0.5) -> None:
        """Activate the calibration, read serial number, units, counts per unit and matrix.

        Each request waits up to ``timeout_s`` for its answer.

        Raises:
            DeviceAbsentError: the first request got no answer.
            DeviceProtocolError: an answer is missing, malformed or contradicts the request.
        """
        b = self.config.base_id
        index = self.config.calibration_index
        (active,) = self._transact(set_calibration_request(b, index),
                                   [(OP_SET_CALIBRATION, 1)], timeout_s, first=True)
        if active[0] != index:
            raise DeviceProtocolError(f"{self._who}: asked for calibration {index}, the sensor "
                                      f"reports calibration {active[0]} active")
        (serial,) = self._transact(request(b, OP_SERIAL), [(OP_SERIAL, 8)], timeout_s)
        (units,) = self._transact(request(b, OP_UNIT_CODES), [(OP_UNIT_CODES, 2)], timeout_s)
        (counts,) = self._transact(request(b, OP_COUNTS_PER_UNIT), [(OP_COUNTS_PER_UNIT, 8)],
                                   timeout_s)
        rows = []
        for row in range(6):
            frames = self._transact(matrix_row_request(b, row),
                                    [(OP_MATRIX_A, 8), (OP_MATRIX_B, 8), (OP_MATRIX_C, 8)],
                                    timeout_s)
            rows.append(self._decoded(decode_matrix_row, frames, f"matrix row {row}"))
        self.serial_number = self._decoded(decode_serial, serial, "serial number")
        force_code, torque_code = self._decoded(decode_unit_codes, units, "unit codes")
        cpf, cpt = self._decoded(decode_counts_per_unit, counts, "counts per unit")
        matrix = np.array(rows)
        if abs(np.linalg.det(matrix)) == 0.0 or not np.all(np.isfinite(matrix)):
            raise DeviceProtocolError(f"{self._who}: calibration {index} matrix is singular")
        self.calibration_matrix = matrix
        self.counts_per_force, self.counts_per_torque = cpf, cpt
        self.force_unit, n_per_unit = FORCE_UNITS[force_code]
        self.torque_unit, nm_per_unit = TORQUE_UNITS[torque_code]
        self._cpf_si = cpf / n_per_unit
        self._cpt_si = cpt / nm_per_unit
        self._matrix_rows = matrix.tolist()
        self._per_unit = (self._cpf_si,) * 3 + (self._cpt_si,) * 3
        self._pending_a = None
        logger.info("%s: serial %s, calibration %d, %d counts/%s, %d counts/%s", self._who,
                    self.serial_number, index, cpf, self.force_unit, cpt, self.torque_unit)

    # -- per cycle ---------------------------------------------------------------------------------
    def request_frames(self) -> list[can.Message]:
        """The per-cycle request (read gauges); starts a new cycle (``fresh`` goes False)."""
        self._require_configured()
        self._fresh = False
        self._pending_a = None
        return [self._gauge_request]

    def on_frame(self, msg: can.Message) -> bool:
        """Take a received frame; True if it is on this sensor's ids (used or counted bad)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return False
        opcode = self._ids.get(msg.arbitration_id)
        if opcode is None:
            return False
        data = msg.data[:msg.dlc]  # a copy (bytearray)
        if self.calibration_matrix is None:
            self.counters.bad_frames += 1  # nothing is expected before configure()
        elif opcode == OP_READ_GAUGES and len(data) == _GAUGE_A.size:
            self._pending_a = _GAUGE_A.unpack(data)
        elif opcode == OP_GAUGES_B and len(data) == _GAUGE_B.size:
            if self._pending_a is None:
                self.counters.unpaired_frames += 1
            else:
                status, g0, g2, g4 = self._pending_a
                g1, g3, g5 = _GAUGE_B.unpack(data)
                self._pending_a = None
                self._sample((g0, g1, g2, g3, g4, g5), status)
        else:
            self.counters.bad_frames += 1
            logger.debug("%s: unexpected frame id 0x%03X data %s dropped", self._who,
                         msg.arbitration_id, data.hex(" "))
        return True

    @property
    def sample_ready(self) -> bool:
        """Both gauge frames of this cycle's request arrived (``reading().fresh``, cheaply)."""
        return self._fresh

    def reading(self) -> FtReading:
        """The newest sample (see :class:`FtReading`)."""
        return FtReading(wrench_sensor=np.array(self._wrench), status=self._status,
                         fresh=self._fresh, saturated=self._saturated)

    def wrench_sample(self) -> tuple[bool, list[float]]:
        """``(fresh, wrench_sensor)`` of :meth:`reading`, as plain floats (the HAL's cycle): the
        driver's own list, replaced at each sample, to be read and not changed."""
        return self._fresh, self._wrench

    @property
    def fault(self) -> str | None:
        """Why the newest sample must not be trusted (status error bits, saturation), or None."""
        if self._gauges is None or (self._status == 0 and not self._saturated):
            return None
        problems = status_errors(self._status & ~STATUS_GAUGE_SATURATION)
        if self._saturated:
            problems.insert(0, "gauge saturated (overload)")
        if not problems:
            return None
        return f"{self._who}: {', '.join(problems)} (status 0x{self._status:04X})"

    # -- bias -------------------------------------------------------------------------------------
    def tare(self, n_samples: int = 32, timeout_s: float | None = None) -> None:
        """Software bias: the mean gauges of the next ``n_samples`` good samples become the bias.

        Samples with status errors or saturation are not used. With ``timeout_s`` None the tare
        is armed and completes as the loop delivers samples through :meth:`on_frame`
        (:attr:`taring` is True until then; readings keep the old bias meanwhile). With a
        timeout, this call requests and reads the samples itself: only outside the loop.

        Raises:
            DeviceAbsentError: (blocking) no sample at all within ``timeout_s``.
            HalError: (blocking) fewer than ``n_samples`` good samples within ``timeout_s``.
        """
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        self._require_configured()
        self._tare_wanted, self._tare_sum, self._tare_count = n_samples, np.zeros(6), 0
        if timeout_s is None:
            return
        deadline = time.monotonic() + timeout_s
        samples_before = self.counters.samples
        while self.taring:
            for msg in self.request_frames():
                self.bus.send(msg)
            while not self._fresh:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                msg = self.bus.recv(timeout=remaining)
                if msg is not None:
                    self.on_frame(msg)
            if time.monotonic() >= deadline and self.taring:
                got = self._tare_count
                self._tare_wanted = 0
                if self.counters.samples == samples_before:
                    raise DeviceAbsentError(f"{self._who}: no sample within {timeout_s:g} s")
                raise HalError(f"{self._who}: tare got {got} of {n_samples} good samples "
                               f"within {timeout_s:g} s; bias unchanged")

    @property
    def taring(self) -> bool:
        return self._tare_count < self._tare_wanted

    @property
    def bias_gauges(self) -> np.ndarray:
        """The software bias (gauge counts) subtracted before the matrix."""
        return np.array(self._bias)

    def clear_tare(self) -> None:
        self._bias = (0.0,) * 6
        self._tare_wanted = 0

    # -- helpers -----------------------------------------------------------------------------------
    def _sample(self, gauges: tuple[int, ...], status: int) -> None:
        self.counters.samples += 1
        self._gauges, self._status = gauges, status
        self._saturated = is_saturated(gauges, status)
        if self.taring and status == 0 and not self._saturated:
            self._tare_sum += gauges
            self._tare_count += 1
            if not self.taring:
                self._bias = tuple((self._tare_sum / self._tare_count).tolist())
                self._tare_wanted = 0
                logger.info("%s: tared on %d samples, bias %s", self._who, self._tare_count,
                            np.round(self._bias, 1))
        self._wrench = wrench_from_gauges(gauges, self._matrix_rows, self._per_unit,
                                          self._bias)
        self._fresh = True

    def _require_configured(self) -> None:
        if self.calibration_matrix is None:
            raise HalError(f"{self._who}: configure() first (no calibration read yet)")

    def _decoded(self, decode, data, what: str):
        try:
            return decode(data)
        except ValueError as exc:
            raise DeviceProtocolError(f"{self._who}: bad {what}: {exc}") from exc

    def _transact(self, msg: can.Message, expected: list[tuple[int, int]], timeout_s: float,
                  first: bool = False) -> list[bytes]:
        """Send ``msg`` and collect one response per ``(opcode, length)`` of ``expected``."""
        wanted = {frame_id(self.config.base_id, op): (i, length)
                  for i, (op, length) in enumerate(expected)}
        got: list[bytes | None] = [None] * len(expected)
        heard = False
        self.bus.send(msg)
        deadline = time.monotonic() + timeout_s
        while any(g is None for g in got):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            reply = self.bus.recv(timeout=remaining)
            if reply is None or reply.is_error_frame or reply.is_remote_frame \
                    or reply.is_extended_id or reply.arbitration_id not in self._ids:
                continue
            heard = True
            slot = wanted.get(reply.arbitration_id)
            data = bytes(reply.data[:reply.dlc])
            if slot is None or len(data) != slot[1] or got[slot[0]] is not None:
                self.counters.bad_frames += 1
                continue
            got[slot[0]] = data
        if all(g is not None for g in got):
            return got
        what = f"opcode 0x{msg.arbitration_id & 0xF:X}"
        if first and not heard:
            raise DeviceAbsentError(f"{self._who} did not answer ({what}) within {timeout_s:g} s:"
                                    f" check power, wiring, termination, bitrate and base id")
        missing = [f"0x{op:X}" for (op, _), g in zip(expected, got, strict=True) if g is None]
        raise DeviceProtocolError(f"{self._who}: no valid response {', '.join(missing)} to "
                                  f"{what} within {timeout_s:g} s")
