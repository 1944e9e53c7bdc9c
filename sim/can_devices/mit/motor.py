"""An emulated MIT-protocol actuator (T-Motor AK / CubeMars) answering on a python-can bus.

It behaves as the firmware does (protocol in :mod:`common.can.mit`): it listens on its CAN id,
answers every 8-byte frame addressed to it with one reply on the host id (motor id in byte 0),
enters/exits motor mode and zeroes on the special frames, and applies
``t_ff + kp (p_des - p) + kd (v_des - v)`` (clipped to +-T_MAX) only in motor mode and without
an error. The reported position wraps at +-P_MAX, velocity and torque saturate at their ranges,
all quantized by the wire format. A frame of another length on its id is ignored.

The mechanics are a plant behind a two-method interface (:class:`PlantJoint`), at the actuator's
output shaft: ``apply_torque(motor_torque_Nm)`` holds a torque until the next call and
``read() -> (motor_angle_rad, motor_velocity_rad_s)``. :class:`InertiaPlant` is a rigid inertia
that the caller steps, for lockstep tests with a closed-form answer.

There is no back door: a driver learns only what the reply frames say. Fault injection:
:meth:`MitMotorEmulator.inject_error` makes the motor report an error code (and, like the
firmware, stop producing torque) until it is cleared.

CAN timeout (``can_timeout_s``, off by default): in motor mode, when no frame has come for that
long the motor drops its command (zero torque, gains and feed-forward), as the firmwares with a
CAN timeout setting do; the next command applies again. The protocol has no object for it, so
it is set on the motor, never over CAN (:mod:`common.can.mit`, "Watchdog").
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Protocol

import can

from common.can.mit import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    MODEL_LIMITS,
    SET_ZERO,
    MitCommand,
    MitReply,
    pack_reply,
    unpack_command,
)
from sim.can_devices.threaded import ThreadedEmulator

logger = logging.getLogger(__name__)

__all__ = ["PlantJoint", "InertiaPlant", "MitMotorEmulator"]


class PlantJoint(Protocol):
    """The mechanics behind an emulated actuator, at its output shaft."""

    def apply_torque(self, motor_torque_Nm: float) -> None:
        """Hold this torque (N m) from now until the next call."""

    def read(self) -> tuple[float, float]:
        """``(motor_angle_rad, motor_velocity_rad_s)`` now."""


class InertiaPlant:
    """A rigid inertia (kg m^2) at the actuator output shaft, advanced by :meth:`step`.

    The step is exact for a torque held constant over it: ``v += a dt``,
    ``x += v dt + a dt^2 / 2`` with ``a = (torque - damping v) / inertia`` (exact only when
    ``damping`` is zero).
    """

    def __init__(self, inertia: float, angle: float = 0.0, velocity: float = 0.0,
                 damping: float = 0.0):
        if not inertia > 0:
            raise ValueError(f"inertia must be > 0, got {inertia}")
        self.inertia = inertia  # kg m^2
        self.damping = damping  # N m s/rad
        self.angle = angle  # rad
        self.velocity = velocity  # rad/s
        self.torque = 0.0  # N m, held

    def apply_torque(self, motor_torque_Nm: float) -> None:
        self.torque = float(motor_torque_Nm)

    def read(self) -> tuple[float, float]:
        return self.angle, self.velocity

    def step(self, dt: float) -> None:
        a = (self.torque - self.damping * self.velocity) / self.inertia
        self.angle += self.velocity * dt + 0.5 * a * dt * dt
        self.velocity += a * dt


class MitMotorEmulator(ThreadedEmulator):
    """One MIT motor on ``bus`` (see the module docstring).

    Use :meth:`process` from the test's own loop (lockstep, deterministic) or
    :meth:`start_thread` / :meth:`stop` to answer in the background.
    """

    def __init__(self, bus: can.BusABC, can_id: int, model: str = "AK80-9",
                 plant: PlantJoint | None = None, master_id: int = 0x000,
                 reply_length: int = 8, temperature_C: float = 30.0,
                 can_timeout_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic):
        if reply_length not in (6, 8):
            raise ValueError("reply_length must be 6 (older firmware) or 8")
        self.bus = bus
        self.can_id = can_id
        self.model = model
        self.limits = MODEL_LIMITS[model]
        self.plant: PlantJoint = plant if plant is not None else InertiaPlant(1e-3)
        self.master_id = master_id
        self.reply_length = reply_length
        self.temperature_C = temperature_C  # reported in 8-byte replies
        self.motor_mode = False
        self.error_code = 0
        self.zero_angle = 0.0  # plant angle at the encoder zero (rad)
        self.last_command: MitCommand | None = None
        self.applied_torque = 0.0  # N m, what the motor produces now
        self.frames_received = 0  # frames on this motor's id (any length)
        self.replies_sent = 0
        self.can_timeout_s = can_timeout_s  # None: no CAN timeout (the firmware default)
        self._clock = clock
        self._last_frame_at: float | None = None
        self.timeouts = 0  # commands dropped by the CAN timeout
        self.timers_in_process = True  # a host that drains its buses first runs them itself

    # -- fault injection -------------------------------------------------------------------------
    def inject_error(self, code: int) -> None:
        """Report ``code`` in every reply (0 clears it); torque is zero while it is set."""
        self.error_code = int(code)
        if code:
            self._apply(0.0)

    # -- running -----------------------------------------------------------------------------------
    def thread_name(self) -> str:
        return f"mit-emulator-{self.can_id}"

    def check_timers(self) -> None:
        """The CAN timeout (module docstring), on the motor's clock."""
        if (self.can_timeout_s is None or self._last_frame_at is None or not self.motor_mode
                or self._clock() - self._last_frame_at <= self.can_timeout_s):
            return
        self._last_frame_at = None
        self.last_command = None
        self.timeouts += 1
        self._apply(0.0)

    def next_timer_s(self) -> float | None:
        if self.can_timeout_s is None or self._last_frame_at is None or not self.motor_mode:
            return None
        return max(0.0, self._last_frame_at + self.can_timeout_s - self._clock())

    @property
    def is_enabled(self) -> bool:
        """In motor mode (torque may be applied)."""
        return self.motor_mode

    uses_sync = False  # the device host steps the plant on its commands (sim.can_devices.host)

    def is_cyclic_command(self, msg: can.Message) -> bool:
        """``msg`` is a command frame to this motor (8 bytes, not a special frame): the HAL
        sends one per cycle, so the device host runs a period on them."""
        return (msg.arbitration_id == self.can_id and msg.dlc == 8
                and bytes(msg.data[:7]) != b"\xff" * 7)

    def process(self, timeout: float = 0.0) -> int:
        handled = super().process(timeout)
        if self.timers_in_process:
            self.check_timers()
        return handled

    def handle(self, msg: can.Message) -> bool:
        """React to one frame as the firmware does; True if it was addressed to this motor."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id \
                or msg.arbitration_id != self.can_id:
            return False
        self.frames_received += 1
        self._last_frame_at = self._clock()
        data = bytes(msg.data[:msg.dlc])
        if len(data) != 8:
            return True  # the firmware only takes 8-byte frames
        if data == ENTER_MOTOR_MODE:
            self.motor_mode = True
        elif data == EXIT_MOTOR_MODE:
            self.motor_mode = False
            self._apply(0.0)
        elif data == SET_ZERO:
            self.zero_angle = self.plant.read()[0]
        else:
            command = unpack_command(data, self.limits)
            self.last_command = command
            if self.motor_mode and not self.error_code:
                p, v = self._position_velocity()
                torque = (command.torque + command.kp * (command.position - p)
                          + command.kd * (command.velocity - v))
                self._apply(torque)
            else:
                self._apply(0.0)
        self._reply()
        return True

    # -- helpers -----------------------------------------------------------------------------------
    def _position_velocity(self) -> tuple[float, float]:
        angle, velocity = self.plant.read()
        return angle - self.zero_angle, velocity

    def _apply(self, torque: float) -> None:
        t_max = self.limits.t_max
        self.applied_torque = min(t_max, max(-t_max, torque))
        self.plant.apply_torque(self.applied_torque)

    def _reply(self) -> None:
        p, v = self._position_velocity()
        long_reply = self.reply_length == 8
        reply = MitReply(
            motor_id=self.can_id, position=p, velocity=v, torque=self.applied_torque,
            temperature=self.temperature_C if long_reply else None,
            error_code=self.error_code if long_reply else None,
        )
        self.bus.send(can.Message(arbitration_id=self.master_id,
                                  data=pack_reply(reply, self.limits), is_extended_id=False))
        self.replies_sent += 1
