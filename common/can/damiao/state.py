"""The state a Damiao motor reports in its feedback's ERR nibble (package docstring)."""

from __future__ import annotations

from enum import Enum

__all__ = ["MotorState"]


class MotorState(Enum):
    """ERR of the feedback frame: disabled, enabled, or a fault (the motor is off)."""

    DISABLED = 0x0
    ENABLED = 0x1
    OVER_VOLTAGE = 0x8
    UNDER_VOLTAGE = 0x9
    OVER_CURRENT = 0xA
    MOS_OVER_TEMPERATURE = 0xB
    ROTOR_OVER_TEMPERATURE = 0xC
    COMMUNICATION_LOST = 0xD
    OVERLOAD = 0xE
    UNKNOWN = -1  # a code the sources do not define (treated as a fault)

    @classmethod
    def of(cls, code: int) -> MotorState:
        try:
            return cls(code)
        except ValueError:
            return cls.UNKNOWN

    @property
    def is_fault(self) -> bool:
        return self not in (MotorState.DISABLED, MotorState.ENABLED)
