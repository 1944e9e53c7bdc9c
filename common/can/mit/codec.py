"""MIT protocol codec: the command and reply bit fields (package docstring).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.can.mit.objects import (
    FIELD_BITS,
    POSITION_BITS,
    REPLY_LENGTHS,
    SPECIAL_FRAMES,
    MitLimits,
)

__all__ = [
    "MitCommand",
    "MitReply",
    "decode_temperature",
    "encode_temperature",
    "float_to_uint",
    "pack_command",
    "pack_reply",
    "uint_to_float",
    "unpack_command",
    "unpack_reply",
]


# -- codec -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MitCommand:
    """A decoded command (actuator output shaft): rad, rad/s, N m/rad, N m s/rad, N m."""

    position: float
    velocity: float
    kp: float
    kd: float
    torque: float


@dataclass(frozen=True)
class MitReply:
    """A decoded reply (actuator output shaft).

    ``temperature`` (deg C) and ``error_code`` are None for a 6-byte reply (older firmware).
    ``position`` is wrapped into [-p_max, p_max].
    """

    motor_id: int
    position: float  # rad
    velocity: float  # rad/s
    torque: float  # N m (the firmware's torque estimate from the q-axis current)
    temperature: float | None = None  # deg C
    error_code: int | None = None


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """``x`` clipped to [lo, hi], mapped onto 0 .. 2**bits - 1 by truncation (module docstring).

    Raises:
        ValueError: ``x`` is NaN or infinite.
    """
    if not math.isfinite(x):
        raise ValueError(f"cannot encode a non-finite value {x!r}")
    top = (1 << bits) - 1
    if x >= hi:
        return top
    if x <= lo:
        return 0
    return min(top, max(0, int((x - lo) * top / (hi - lo))))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """Inverse map of :func:`float_to_uint` (exact at both ends)."""
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def pack_command(p: float, v: float, kp: float, kd: float, t: float, limits: MitLimits) -> bytes:
    """Encode a command; every value is clipped to its range first (module docstring).

    Raises:
        ValueError: a value is NaN or infinite.
    """
    for name, value in (("p", p), ("v", v), ("kp", kp), ("kd", kd), ("t", t)):
        if not math.isfinite(value):
            raise ValueError(f"MIT command field {name} must be finite, got {value!r}")
    p_u = float_to_uint(p, -limits.p_max, limits.p_max, POSITION_BITS)
    v_u = float_to_uint(v, -limits.v_max, limits.v_max, FIELD_BITS)
    kp_u = float_to_uint(kp, 0.0, limits.kp_max, FIELD_BITS)
    kd_u = float_to_uint(kd, 0.0, limits.kd_max, FIELD_BITS)
    t_u = float_to_uint(t, -limits.t_max, limits.t_max, FIELD_BITS)
    word = (p_u << 48) | (v_u << 36) | (kp_u << 24) | (kd_u << 12) | t_u
    return word.to_bytes(8, "big")


def unpack_command(data: bytes, limits: MitLimits) -> MitCommand:
    """Decode an 8-byte command (what the motor does with it; the emulator's side).

    Raises:
        ValueError: not 8 bytes, or one of the special frames.
    """
    data = bytes(data)
    if len(data) != 8:
        raise ValueError(f"an MIT command is 8 bytes, got {len(data)}")
    if data in SPECIAL_FRAMES:
        raise ValueError(f"{data.hex(' ')} is a special frame, not a command")
    word = int.from_bytes(data, "big")
    mask = (1 << FIELD_BITS) - 1
    return MitCommand(
        position=uint_to_float(word >> 48, -limits.p_max, limits.p_max, POSITION_BITS),
        velocity=uint_to_float((word >> 36) & mask, -limits.v_max, limits.v_max, FIELD_BITS),
        kp=uint_to_float((word >> 24) & mask, 0.0, limits.kp_max, FIELD_BITS),
        kd=uint_to_float((word >> 12) & mask, 0.0, limits.kd_max, FIELD_BITS),
        torque=uint_to_float(word & mask, -limits.t_max, limits.t_max, FIELD_BITS),
    )


def decode_temperature(byte: int) -> float:
    """Temperature of reply byte 6, deg C: ASSUMED unsigned whole degrees without offset."""
    return float(byte)


def encode_temperature(temperature_C: float) -> int:
    """Inverse of :func:`decode_temperature`, clipped to one byte."""
    return int(min(255, max(0, round(temperature_C))))


def pack_reply(reply: MitReply, limits: MitLimits) -> bytes:
    """Encode a reply: 6 bytes, or 8 when ``temperature`` and ``error_code`` are given.

    The position is wrapped into [-p_max, p_max) first, as the firmware reports it; velocity
    and torque are clipped.
    """
    if not 0 <= reply.motor_id <= 0xFF:
        raise ValueError(f"motor id must fit in one byte, got {reply.motor_id}")
    span = 2.0 * limits.p_max
    position = (reply.position + limits.p_max) % span - limits.p_max
    p_u = float_to_uint(position, -limits.p_max, limits.p_max, POSITION_BITS)
    v_u = float_to_uint(reply.velocity, -limits.v_max, limits.v_max, FIELD_BITS)
    t_u = float_to_uint(reply.torque, -limits.t_max, limits.t_max, FIELD_BITS)
    word = (reply.motor_id << 40) | (p_u << 24) | (v_u << 12) | t_u
    data = word.to_bytes(6, "big")
    if reply.temperature is None and reply.error_code is None:
        return data
    temperature = encode_temperature(reply.temperature if reply.temperature is not None else 0)
    error = reply.error_code or 0
    if not 0 <= error <= 0xFF:
        raise ValueError(f"error code must fit in one byte, got {error}")
    return data + bytes([temperature, error])


def unpack_reply(data: bytes, limits: MitLimits) -> MitReply:
    """Decode a 6- or 8-byte reply (module docstring).

    Raises:
        ValueError: the length is neither 6 nor 8.
    """
    data = bytes(data)
    if len(data) not in REPLY_LENGTHS:
        raise ValueError(f"an MIT reply is 6 or 8 bytes, got {len(data)}")
    word = int.from_bytes(data[:6], "big")
    mask = (1 << FIELD_BITS) - 1
    temperature = error = None
    if len(data) == 8:
        temperature = decode_temperature(data[6])
        error = data[7]
    return MitReply(
        motor_id=word >> 40,
        position=uint_to_float((word >> 24) & 0xFFFF, -limits.p_max, limits.p_max,
                               POSITION_BITS),
        velocity=uint_to_float((word >> 12) & mask, -limits.v_max, limits.v_max, FIELD_BITS),
        torque=uint_to_float(word & mask, -limits.t_max, limits.t_max, FIELD_BITS),
        temperature=temperature,
        error_code=error,
    )
