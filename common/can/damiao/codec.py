"""Damiao MIT-mode codec: command and feedback frames (package docstring for the layout)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.can.damiao.objects import (
    FIELD_BITS,
    FRAME_LENGTH,
    KD_MAX,
    KP_MAX,
    POSITION_BITS,
    DamiaoLimits,
)

__all__ = ["Command", "Feedback", "float_to_uint", "pack_command", "pack_feedback",
           "uint_to_float", "unpack_command", "unpack_feedback"]


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """``x`` clipped to ``[lo, hi]`` and mapped onto ``bits`` bits, truncated.

    Raises:
        ValueError: ``x`` is not finite.
    """
    if not math.isfinite(x):
        raise ValueError(f"{x!r} is not finite")
    x = min(hi, max(lo, x))
    return int((x - lo) * ((1 << bits) - 1) / (hi - lo))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


@dataclass(frozen=True)
class Command:
    position: float  # rad, p_des
    velocity: float  # rad/s, v_des
    kp: float  # N m/rad
    kd: float  # N m s/rad
    torque: float  # N m, t_ff


@dataclass(frozen=True)
class Feedback:
    motor_id: int  # the low 4 bits of the motor's CAN_ID
    state: int  # ERR nibble (common.can.damiao.state.MotorState)
    position: float  # rad (wraps at +-p_max)
    velocity: float  # rad/s
    torque: float  # N m
    mos_temperature_C: int
    rotor_temperature_C: int


def pack_command(command: Command, limits: DamiaoLimits) -> bytes:
    """The 8 bytes of an MIT command."""
    p = float_to_uint(command.position, -limits.p_max, limits.p_max, POSITION_BITS)
    v = float_to_uint(command.velocity, -limits.v_max, limits.v_max, FIELD_BITS)
    kp = float_to_uint(command.kp, 0.0, KP_MAX, FIELD_BITS)
    kd = float_to_uint(command.kd, 0.0, KD_MAX, FIELD_BITS)
    t = float_to_uint(command.torque, -limits.t_max, limits.t_max, FIELD_BITS)
    return bytes([p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | kp >> 8, kp & 0xFF, kd >> 4,
                  (kd & 0xF) << 4 | t >> 8, t & 0xFF])


def unpack_command(data: bytes, limits: DamiaoLimits) -> Command:
    """An MIT command as the motor reads it.

    Raises:
        ValueError: not 8 bytes.
    """
    if len(data) != FRAME_LENGTH:
        raise ValueError(f"a Damiao MIT command is {FRAME_LENGTH} bytes, got {len(data)}")
    d = data
    p = d[0] << 8 | d[1]
    v = d[2] << 4 | d[3] >> 4
    kp = (d[3] & 0xF) << 8 | d[4]
    kd = d[5] << 4 | d[6] >> 4
    t = (d[6] & 0xF) << 8 | d[7]
    return Command(uint_to_float(p, -limits.p_max, limits.p_max, POSITION_BITS),
                   uint_to_float(v, -limits.v_max, limits.v_max, FIELD_BITS),
                   uint_to_float(kp, 0.0, KP_MAX, FIELD_BITS),
                   uint_to_float(kd, 0.0, KD_MAX, FIELD_BITS),
                   uint_to_float(t, -limits.t_max, limits.t_max, FIELD_BITS))


def pack_feedback(feedback: Feedback, limits: DamiaoLimits) -> bytes:
    """The 8 bytes of a feedback frame (what the motor sends)."""
    p = float_to_uint(feedback.position, -limits.p_max, limits.p_max, POSITION_BITS)
    v = float_to_uint(feedback.velocity, -limits.v_max, limits.v_max, FIELD_BITS)
    t = float_to_uint(feedback.torque, -limits.t_max, limits.t_max, FIELD_BITS)
    return bytes([(feedback.state & 0xF) << 4 | feedback.motor_id & 0xF, p >> 8, p & 0xFF,
                  v >> 4, (v & 0xF) << 4 | t >> 8, t & 0xFF,
                  min(255, max(0, round(feedback.mos_temperature_C))),
                  min(255, max(0, round(feedback.rotor_temperature_C)))])


def unpack_feedback(data: bytes, limits: DamiaoLimits) -> Feedback:
    """A feedback frame.

    Raises:
        ValueError: not 8 bytes.
    """
    if len(data) != FRAME_LENGTH:
        raise ValueError(f"a Damiao feedback frame is {FRAME_LENGTH} bytes, got {len(data)}")
    d = data
    p = d[1] << 8 | d[2]
    v = d[3] << 4 | d[4] >> 4
    t = (d[4] & 0xF) << 8 | d[5]
    return Feedback(motor_id=d[0] & 0xF, state=d[0] >> 4,
                    position=uint_to_float(p, -limits.p_max, limits.p_max, POSITION_BITS),
                    velocity=uint_to_float(v, -limits.v_max, limits.v_max, FIELD_BITS),
                    torque=uint_to_float(t, -limits.t_max, limits.t_max, FIELD_BITS),
                    mos_temperature_C=d[6], rotor_temperature_C=d[7])
