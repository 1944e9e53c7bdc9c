"""An emulated Damiao DM-J motor in MIT mode answering on a python-can bus.

It behaves as the protocol of :mod:`common.can.damiao` says: it listens on its CAN_ID,
answers every 8-byte frame there with one feedback frame on its Master ID, enables, disables,
saves the zero and clears an error on the special frames, and applies ``Kp (p_des - p) +
Kd (v_des - v) + t_ff`` (clipped to +-TMAX) only while enabled and without a fault. Frames of
another length are ignored. Fault injection (:meth:`DamiaoMotorEmulator.inject_fault`) puts it
in a fault state (8..E): torque off, the state in every feedback, until CLEAR_ERROR. Its CAN
timeout (``can_timeout_s``, off by default, as the motor's parameter) disables it with state
COMMUNICATION_LOST when no frame comes for that long while enabled.

The mechanics are a plant behind ``apply_torque(torque_Nm)`` / ``read() -> (angle, velocity)``
at the output shaft; no back door: a driver learns only what the feedback says.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from common.can.damiao.codec import Feedback, pack_feedback, unpack_command
from common.can.damiao.objects import (
    CLEAR_ERROR,
    DISABLE,
    ENABLE,
    FRAME_LENGTH,
    MODEL_LIMITS,
    SAVE_ZERO,
)
from common.can.damiao.state import MotorState
from sim.can_devices.threaded import ThreadedEmulator

__all__ = ["DamiaoMotorEmulator", "RigidRotor"]


class RigidRotor:
    """A rigid inertia the caller steps (``step(dt)``), for lockstep tests."""

    def __init__(self, inertia_kg_m2: float):
        self.inertia = inertia_kg_m2
        self.angle = 0.0  # rad
        self.velocity = 0.0  # rad/s
        self.torque = 0.0  # N m

    def apply_torque(self, torque_Nm: float) -> None:
        self.torque = torque_Nm

    def read(self) -> tuple[float, float]:
        return self.angle, self.velocity

    def step(self, dt: float) -> None:
        """Exact over ``dt`` for a constant torque."""
        acceleration = self.torque / self.inertia
        self.angle += self.velocity * dt + 0.5 * acceleration * dt * dt
        self.velocity += acceleration * dt


class DamiaoMotorEmulator(ThreadedEmulator):
    """One Damiao motor on ``bus`` (module docstring)."""

    uses_sync = False  # the device host steps the plant on its commands

    def __init__(self, bus: can.BusABC, can_id: int, master_id: int, model: str = "DM-J4310",
                 plant=None, temperature_C: float = 35.0, can_timeout_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.bus = bus
        self.can_id, self.master_id = can_id, master_id
        self.limits = MODEL_LIMITS[model]
        self.plant = plant if plant is not None else RigidRotor(1e-3)
        self.state = MotorState.DISABLED
        self.temperature_C = temperature_C  # reported as T_MOS and T_Rotor
        self.zero_angle = 0.0
        self.applied_torque = 0.0  # N m, what the motor produces now
        self.frames_received = 0
        self.can_timeout_s = can_timeout_s
        self._clock = clock
        self._last_frame_at: float | None = None
        self.timers_in_process = True  # a host that drains its buses first runs them itself

    def thread_name(self) -> str:
        return f"damiao-emulator-{self.can_id}"

    def accepts(self, can_id: int) -> bool:
        return can_id == self.can_id

    @property
    def is_enabled(self) -> bool:
        return self.state is MotorState.ENABLED

    def is_cyclic_command(self, msg: can.Message) -> bool:
        """An MIT command to this motor (the HAL sends one per cycle)."""
        return (msg.arbitration_id == self.can_id and msg.dlc == FRAME_LENGTH
                and bytes(msg.data[:7]) != b"\xff" * 7)

    def inject_fault(self, state: MotorState) -> None:
        """Enter fault ``state`` (8..E): torque off until CLEAR_ERROR."""
        if not state.is_fault:
            raise ValueError(f"{state} is not a fault state")
        self.state = state
        self._apply(0.0)

    def check_timers(self) -> None:
        if (self.can_timeout_s is None or self._last_frame_at is None
                or self.state is not MotorState.ENABLED
                or self._clock() - self._last_frame_at <= self.can_timeout_s):
            return
        self.state = MotorState.COMMUNICATION_LOST
        self._apply(0.0)

    def next_timer_s(self) -> float | None:
        if self.can_timeout_s is None or self._last_frame_at is None \
                or self.state is not MotorState.ENABLED:
            return None
        return max(0.0, self._last_frame_at + self.can_timeout_s - self._clock())

    def process(self, timeout: float = 0.0) -> int:
        handled = super().process(timeout)
        if self.timers_in_process:
            self.check_timers()
        return handled

    def handle(self, msg: can.Message) -> bool:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id \
                or msg.arbitration_id != self.can_id:
            return False
        self.frames_received += 1
        self._last_frame_at = self._clock()
        data = bytes(msg.data[:msg.dlc])
        if len(data) != FRAME_LENGTH:
            return True  # ignored, unanswered
        if data == ENABLE:
            if not self.state.is_fault:
                self.state = MotorState.ENABLED
        elif data == DISABLE:
            if not self.state.is_fault:
                self.state = MotorState.DISABLED
            self._apply(0.0)
        elif data == CLEAR_ERROR:
            self.state = MotorState.DISABLED
            self._apply(0.0)
        elif data == SAVE_ZERO:
            self.zero_angle = self.plant.read()[0]
        else:
            command = unpack_command(data, self.limits)
            if self.state is MotorState.ENABLED:
                p, v = self._position_velocity()
                self._apply(command.torque + command.kp * (command.position - p)
                            + command.kd * (command.velocity - v))
            else:
                self._apply(0.0)
        self._reply()
        return True

    def _position_velocity(self) -> tuple[float, float]:
        angle, velocity = self.plant.read()
        return angle - self.zero_angle, velocity

    def _apply(self, torque: float) -> None:
        t_max = self.limits.t_max
        self.applied_torque = min(t_max, max(-t_max, torque))
        self.plant.apply_torque(self.applied_torque)

    def _reply(self) -> None:
        p, v = self._position_velocity()
        p_max = self.limits.p_max
        wrapped = (p + p_max) % (2 * p_max) - p_max  # the 16-bit field covers one span
        feedback = Feedback(motor_id=self.can_id & 0xF, state=self.state.value, position=wrapped,
                            velocity=v, torque=self.applied_torque,
                            mos_temperature_C=self.temperature_C,
                            rotor_temperature_C=self.temperature_C)
        self.bus.send(can.Message(arbitration_id=self.master_id,
                                  data=pack_feedback(feedback, self.limits),
                                  is_extended_id=False))
