"""CiA 402 power state machine: states, device control commands, controlword and statusword
coding (CiA 402, "state machine" and "state coding").
"""

from __future__ import annotations

from enum import Enum

__all__ = [
    "NmtState",
    "PowerCommand",
    "PowerState",
    "controlword_command",
    "controlword_for",
    "statusword_to_state",
]


# -- state machine -----------------------------------------------------------------------------


class PowerState(Enum):
    """CiA 402 power drive system states, as the statusword reports them."""

    NOT_READY_TO_SWITCH_ON = "not_ready_to_switch_on"
    SWITCH_ON_DISABLED = "switch_on_disabled"
    READY_TO_SWITCH_ON = "ready_to_switch_on"
    SWITCHED_ON = "switched_on"
    OPERATION_ENABLED = "operation_enabled"
    QUICK_STOP_ACTIVE = "quick_stop_active"
    FAULT_REACTION_ACTIVE = "fault_reaction_active"
    FAULT = "fault"
    UNKNOWN = "unknown"  # no statusword yet, or a bit pattern that is no state of the standard


class PowerCommand(Enum):
    """Device control commands of the controlword (CiA 402, bits 7, 3, 2, 1, 0)."""

    SHUTDOWN = "shutdown"  # -> READY_TO_SWITCH_ON (transitions 2, 6, 8)
    SWITCH_ON = "switch_on"  # -> SWITCHED_ON (3); same bits as DISABLE_OPERATION (5)
    ENABLE_OPERATION = "enable_operation"  # -> OPERATION_ENABLED (4, 16); from READY: 3 then 4
    DISABLE_OPERATION = "disable_operation"  # OPERATION_ENABLED -> SWITCHED_ON (5)
    DISABLE_VOLTAGE = "disable_voltage"  # -> SWITCH_ON_DISABLED (7, 9, 10, 12)
    QUICK_STOP = "quick_stop"  # OPERATION_ENABLED -> QUICK_STOP_ACTIVE (11); else 7, 10
    FAULT_RESET = "fault_reset"  # FAULT -> SWITCH_ON_DISABLED on the rising edge of bit 7 (15)


class NmtState(Enum):
    """CANopen NMT states with the byte the heartbeat carries."""

    INITIALISING = 0x00  # the boot-up message
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F
    UNKNOWN = -1  # nothing heard yet


_CONTROLWORD = {
    PowerCommand.SHUTDOWN: 0x0006,
    PowerCommand.SWITCH_ON: 0x0007,
    PowerCommand.ENABLE_OPERATION: 0x000F,
    PowerCommand.DISABLE_OPERATION: 0x0007,
    PowerCommand.DISABLE_VOLTAGE: 0x0000,
    PowerCommand.QUICK_STOP: 0x0002,
    PowerCommand.FAULT_RESET: 0x0080,
}

# (mask, value, state) on the statusword, CiA 402 table "state coding".
_STATE_CODING = (
    (0x004F, 0x0000, PowerState.NOT_READY_TO_SWITCH_ON),
    (0x004F, 0x0040, PowerState.SWITCH_ON_DISABLED),
    (0x006F, 0x0021, PowerState.READY_TO_SWITCH_ON),
    (0x006F, 0x0023, PowerState.SWITCHED_ON),
    (0x006F, 0x0027, PowerState.OPERATION_ENABLED),
    (0x006F, 0x0007, PowerState.QUICK_STOP_ACTIVE),
    (0x004F, 0x000F, PowerState.FAULT_REACTION_ACTIVE),
    (0x004F, 0x0008, PowerState.FAULT),
)

_FAULT_STATES = (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE)

# Every mask of the coding lies within these bits, so the state is a function of them alone.
_STATE_BITS = 0x006F
assert all(mask & ~_STATE_BITS == 0 for mask, _, _ in _STATE_CODING)


def _decode_state(statusword: int) -> PowerState:
    for mask, value, state in _STATE_CODING:
        if statusword & mask == value:
            return state
    return PowerState.UNKNOWN


# the table above, looked up once per pattern of the state bits (a TPDO1 per drive per cycle)
_STATE_OF_BITS = tuple(_decode_state(bits) for bits in range(_STATE_BITS + 1))


def statusword_to_state(statusword: int) -> PowerState:
    """The power state a statusword 0x6041 reports (UNKNOWN for a pattern of no state)."""
    return _STATE_OF_BITS[statusword & _STATE_BITS]


def controlword_for(command: PowerCommand) -> int:
    """The controlword 0x6040 a host sends for ``command`` (bits 7, 3..0; the rest 0)."""
    return _CONTROLWORD[command]


def controlword_command(controlword: int) -> PowerCommand:
    """The command a device reads from bits 3..0 of a controlword (bit 7 is the separate fault
    reset edge). Every pattern is a command: x0x disable voltage, 01x quick stop, x110 shutdown,
    0111 switch on / disable operation, 1111 enable operation."""
    if not controlword & 0x0002:
        return PowerCommand.DISABLE_VOLTAGE
    if not controlword & 0x0004:
        return PowerCommand.QUICK_STOP
    if not controlword & 0x0001:
        return PowerCommand.SHUTDOWN
    if not controlword & 0x0008:
        return PowerCommand.SWITCH_ON
    return PowerCommand.ENABLE_OPERATION
