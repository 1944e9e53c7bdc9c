"""The lockstep experiments with the slave behind CAN: HAL, frames, emulators, plant.

:class:`CanPlantIO` stands where the lockstep runner reads and commands the plant
(:mod:`sim.experiments`), but goes through the real CAN HAL (``common.can.hal``) and the
device emulators (:mod:`sim.can_devices.host`) over python-can ``virtual`` buses in this
process. Each ``read`` sends SYNC and waits for the replies, so the emulators' thread moves
the plant one period per tick: lockstep, not real time. It is how ``python -m sim experiments
--hal can`` measures what the CAN path changes against the direct plant (quantization, the
drives' one-cycle CST delay, the F/T sensor's counts).
"""

from __future__ import annotations

import itertools

import numpy as np

from common.can.hal import CanSlaveHal
from common.can.hardware import HardwareConfig, load_hardware
from common.config import NodeConfig
from sim.can_devices.host import CanDeviceHost, virtual_bus_pair
from sim.plant import SensorReading, SlavePlant

__all__ = ["CanPlantIO", "DEFAULT_HARDWARE"]

DEFAULT_HARDWARE = "sim/hardware/paper_2dof.toml"
_channels = itertools.count()


class CanPlantIO:
    """``read()`` / ``step(tau)`` of a plant, through the CAN HAL and emulated devices."""

    def __init__(self, plant: SlavePlant, node: NodeConfig, hardware: HardwareConfig | str,
                 joint_names: list[str]):
        hw = hardware if isinstance(hardware, HardwareConfig) else load_hardware(hardware)
        tag = f"lockstep-{next(_channels)}"
        self._device, self._mine = virtual_bus_pair(hw, tag)
        self.plant = plant
        self.host = CanDeviceHost(hw, self._device, plant, joint_names).start_thread()
        # lockstep: wait as long as the emulators need, and never call that a miss; and no
        # drive-side heartbeat watchdog, since lockstep is not real time (the runner may pause
        # between cycles longer than a consumer time)
        self.hal = CanSlaveHal(node, hw, buses=self._mine, reply_timeout_s=0.2,
                               miss_limit=10**9, drive_watchdog=False)
        self.hal.configure()
        self.torque_limit = self.hal.torque_limit
        self._activated = False
        self._k = 0

    def read(self) -> SensorReading:
        r = self.hal.read(self._k)
        self._k += 1
        return SensorReading(t=self.plant.t, q=r.q, v=r.v, wrench_sensor=r.wrench_sensor)

    def step(self, tau: np.ndarray) -> None:
        if not self._activated:
            self.hal.activate()
            self._activated = True
        self.hal.write(self._k, tau)

    @property
    def truth(self):
        return self.plant.truth

    @property
    def wall(self):
        return self.plant.wall

    def close(self) -> None:
        try:
            self.hal.cleanup()
        finally:
            self.host.stop()
            for bus in [*self._device.values(), *self._mine.values()]:
                bus.shutdown()
