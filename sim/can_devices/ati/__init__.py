"""The emulated ATI F/T sensor (:mod:`.sensor`), the device side of :mod:`common.can.ati`."""
