"""The emulated ATI F/T sensor (:mod:`.sensor`), the device side of :mod:`common.can.ati`,
and the factory the simulator's device host builds it with (``AtiFtSensor.emulator``)."""

from __future__ import annotations

import can

from sim.can_devices.ati.sensor import AtiSensorEmulator

__all__ = ["emulator_from_hardware"]


def emulator_from_hardware(table, hw, bus: can.BusABC, wrench_source) -> AtiSensorEmulator:
    """The sensor of the ``[ft_sensor]`` table on ``bus``; ``wrench_source()`` gives the
    wrench it measures (sensor axes, about its origin)."""
    return AtiSensorEmulator(bus, table.base_id, wrench_source=wrench_source)
