"""ATI CAN F/T codec: requests, gauge, matrix, counts-per-unit, serial and unit-code frames, and
the gauges-to-wrench map (package docstring).
"""

from __future__ import annotations

from collections.abc import Sequence

import can
import numpy as np

from common.can.ati.objects import (
    _COUNTS,
    _FLOAT_PAIR,
    _GAUGE_A,
    _GAUGE_B,
    BASE_ID_MAX,
    FORCE_UNITS,
    GAUGE_MAX,
    GAUGE_MIN,
    OP_MATRIX_A,
    OP_READ_GAUGES,
    OP_SET_CALIBRATION,
    REQUEST_PAD,
    STATUS_BITS,
    STATUS_GAUGE_SATURATION,
    TORQUE_UNITS,
)

__all__ = [
    "decode_counts_per_unit",
    "decode_gauge_frames",
    "decode_matrix_row",
    "decode_serial",
    "decode_unit_codes",
    "encode_counts_per_unit",
    "encode_gauge_frames",
    "encode_matrix_row",
    "encode_serial",
    "encode_unit_codes",
    "frame_id",
    "gauge_request",
    "gauges_to_wrench",
    "wrench_from_gauges",
    "is_saturated",
    "matrix_row_request",
    "request",
    "set_calibration_request",
    "status_errors",
]


# -- codec -------------------------------------------------------------------------------------


def frame_id(base_id: int, opcode: int) -> int:
    """The 11-bit CAN id of ``opcode`` for the sensor at ``base_id``."""
    if not 0 <= base_id <= BASE_ID_MAX:
        raise ValueError(f"ATI base id must be 0..0x{BASE_ID_MAX:02X} (7 bits), got {base_id}")
    if not 0 <= opcode <= 0xF:
        raise ValueError(f"ATI opcode must be 0..0xF, got {opcode}")
    return (base_id << 4) | opcode


def request(base_id: int, opcode: int, argument: int | None = None) -> can.Message:
    """A request frame: one argument byte, or :data:`REQUEST_PAD` when there is none."""
    if argument is None:
        data = REQUEST_PAD
    elif 0 <= argument <= 0xFF:
        data = bytes([argument])
    else:
        raise ValueError(f"request argument must be one byte, got {argument}")
    return can.Message(arbitration_id=frame_id(base_id, opcode), data=data, is_extended_id=False)


def gauge_request(base_id: int) -> can.Message:
    """The per-cycle request: read the six strain gauges and the status word."""
    return request(base_id, OP_READ_GAUGES)


def matrix_row_request(base_id: int, row: int) -> can.Message:
    """Read row ``row`` (0 Fx .. 5 Tz) of the active calibration matrix."""
    if not 0 <= row <= 5:
        raise ValueError(f"matrix row must be 0..5, got {row}")
    return request(base_id, OP_MATRIX_A, row)


def set_calibration_request(base_id: int, index: int) -> can.Message:
    """Select the active calibration ``index`` (0..15)."""
    if not 0 <= index <= 15:
        raise ValueError(f"calibration index must be 0..15, got {index}")
    return request(base_id, OP_SET_CALIBRATION, index)


def encode_gauge_frames(status: int, gauges: Sequence[int]) -> tuple[bytes, bytes]:
    """The two gauge responses (opcode 0: status, g0, g2, g4; opcode 1: g1, g3, g5)."""
    g = [int(x) for x in gauges]
    if len(g) != 6:
        raise ValueError(f"six gauges expected, got {len(g)}")
    return _GAUGE_A.pack(status, g[0], g[2], g[4]), _GAUGE_B.pack(g[1], g[3], g[5])


def decode_gauge_frames(data_a: bytes, data_b: bytes) -> tuple[tuple[int, ...], int]:
    """``(gauges g0..g5, status)`` from the two gauge responses.

    Raises:
        ValueError: wrong lengths (8 and 6 bytes).
    """
    if len(data_a) != _GAUGE_A.size or len(data_b) != _GAUGE_B.size:
        raise ValueError(f"gauge responses are {_GAUGE_A.size} and {_GAUGE_B.size} bytes, got "
                         f"{len(data_a)} and {len(data_b)}")
    status, g0, g2, g4 = _GAUGE_A.unpack(bytes(data_a))
    g1, g3, g5 = _GAUGE_B.unpack(bytes(data_b))
    return (g0, g1, g2, g3, g4, g5), status


def encode_matrix_row(row: Sequence[float]) -> tuple[bytes, bytes, bytes]:
    """The three matrix responses of one row (opcodes 2, 3, 4), float32 big-endian."""
    r = [float(x) for x in row]
    if len(r) != 6:
        raise ValueError(f"a matrix row has six values, got {len(r)}")
    return _FLOAT_PAIR.pack(r[0], r[1]), _FLOAT_PAIR.pack(r[2], r[3]), _FLOAT_PAIR.pack(r[4], r[5])


def decode_matrix_row(frames: Sequence[bytes]) -> np.ndarray:
    """One matrix row (6,) from its three responses in opcode order 2, 3, 4.

    Raises:
        ValueError: not three 8-byte frames, or a value is not finite.
    """
    if len(frames) != 3 or any(len(f) != _FLOAT_PAIR.size for f in frames):
        raise ValueError("a matrix row is three 8-byte responses")
    row = np.array([v for f in frames for v in _FLOAT_PAIR.unpack(bytes(f))], dtype=float)
    if not np.all(np.isfinite(row)):
        raise ValueError(f"matrix row has non-finite values: {row}")
    return row


def encode_counts_per_unit(counts_per_force: int, counts_per_torque: int) -> bytes:
    return _COUNTS.pack(counts_per_force, counts_per_torque)


def decode_counts_per_unit(data: bytes) -> tuple[int, int]:
    """``(counts per force unit, counts per torque unit)``.

    Raises:
        ValueError: not 8 bytes, or a count is zero.
    """
    if len(data) != _COUNTS.size:
        raise ValueError(f"counts per unit is {_COUNTS.size} bytes, got {len(data)}")
    cpf, cpt = _COUNTS.unpack(bytes(data))
    if cpf == 0 or cpt == 0:
        raise ValueError(f"counts per unit must be > 0, got {cpf}, {cpt}")
    return cpf, cpt


def encode_serial(serial: str) -> bytes:
    raw = serial.encode("ascii")
    if len(raw) > 8:
        raise ValueError(f"serial number is at most 8 ASCII characters, got {serial!r}")
    return raw.ljust(8, b"\x00")


def decode_serial(data: bytes) -> str:
    """The serial number: 8 ASCII bytes, NUL padded.

    Raises:
        ValueError: not 8 bytes, or not ASCII.
    """
    if len(data) != 8:
        raise ValueError(f"serial number is 8 bytes, got {len(data)}")
    return bytes(data).split(b"\x00", 1)[0].decode("ascii").strip()


def encode_unit_codes(force_code: int, torque_code: int) -> bytes:
    return bytes([force_code, torque_code])


def decode_unit_codes(data: bytes) -> tuple[int, int]:
    """``(force unit code, torque unit code)``.

    Raises:
        ValueError: not 2 bytes, or a code unknown to :data:`FORCE_UNITS`/:data:`TORQUE_UNITS`.
    """
    if len(data) != 2:
        raise ValueError(f"unit codes are 2 bytes, got {len(data)}")
    force, torque = data[0], data[1]
    if force not in FORCE_UNITS or torque not in TORQUE_UNITS:
        raise ValueError(f"unknown unit codes force={force} torque={torque}")
    return force, torque


def status_errors(status: int) -> list[str]:
    """Names of the bits set in a status word (unknown bits are named by number)."""
    return [STATUS_BITS.get(bit, f"reserved bit {bit}") for bit in range(16)
            if status & (1 << bit)]


def is_saturated(gauges: Sequence[int], status: int = 0) -> bool:
    """A gauge is at a rail of its 16-bit range, or the (ASSUMED) saturation bit is set."""
    return bool(status & STATUS_GAUGE_SATURATION) or (
        min(gauges) <= GAUGE_MIN or max(gauges) >= GAUGE_MAX)


def gauges_to_wrench(gauges: Sequence[float], matrix: np.ndarray, cpf: float, cpt: float,
                     bias: Sequence[float] | None = None) -> np.ndarray:
    """The wrench ``[fx fy fz tx ty tz]`` in the sensor frame from six gauge readings.

    ``matrix`` (6, 6) maps gauge counts to F/T counts; ``cpf``/``cpt`` are F/T counts per
    force/torque unit, so the result is in those units (per N and per N m: N and N m).
    ``bias`` (gauge counts) is subtracted first.
    """
    return np.array(wrench_from_gauges(
        gauges, np.asarray(matrix, dtype=float).tolist(), (cpf, cpf, cpf, cpt, cpt, cpt),
        None if bias is None else np.asarray(bias, dtype=float).tolist()))


def wrench_from_gauges(gauges: Sequence[float], rows: Sequence[Sequence[float]],
                       scale: Sequence[float],
                       bias: Sequence[float] | None = None) -> list[float]:
    """:func:`gauges_to_wrench` on plain floats, as the driver runs it for every sample (numpy's
    calls cost more than the 36 products on six values): ``rows`` are the matrix's rows,
    ``scale`` the F/T counts per unit of each axis (``cpf`` three times, then ``cpt``)."""
    g0, g1, g2, g3, g4, g5 = gauges
    if bias is not None:
        b0, b1, b2, b3, b4, b5 = bias
        g0, g1, g2, g3, g4, g5 = g0 - b0, g1 - b1, g2 - b2, g3 - b3, g4 - b4, g5 - b5
    return [(m0 * g0 + m1 * g1 + m2 * g2 + m3 * g3 + m4 * g4 + m5 * g5) / per_unit
            for (m0, m1, m2, m3, m4, m5), per_unit in zip(rows, scale, strict=True)]
