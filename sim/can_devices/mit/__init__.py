"""The emulated MIT motor (:mod:`.motor`), the device side of :mod:`common.can.mit`, and the
factory the simulator's device host builds it with (``MitDrive.emulator``)."""

from __future__ import annotations

import can

from sim.can_devices.mit.motor import MitMotorEmulator

__all__ = ["emulator_from_hardware"]


def emulator_from_hardware(table, hw, bus: can.BusABC, joint) -> MitMotorEmulator:
    """The motor of the ``[[drives]]`` table ``table`` on ``bus``, moving ``joint``."""
    return MitMotorEmulator(bus, table.node_id, table.model, joint)
