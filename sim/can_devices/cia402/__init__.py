"""The emulated CiA 402 drive (:mod:`.drive`), the device side of :mod:`common.can.cia402`."""
