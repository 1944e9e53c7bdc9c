"""The emulated MIT motor (:mod:`.motor`), the device side of :mod:`common.can.mit`."""
