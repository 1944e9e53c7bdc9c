"""A python-can bus wrapper that injects faults: drops, delays, corrupts frames, goes bus-off.

``FaultyBus(inner, ...)`` is a :class:`can.BusABC` in front of any other bus. Faults apply to
what this side receives (and, for bus-off, sends), with their own seeded random stream so a
test run is repeatable:

- ``drop``: probability that a received frame is lost;
- ``drop_ids``: identifiers whose received frames are all lost (a node that stopped answering,
  seen from here); settable at any time;
- ``delay_s``: every received frame is held this long before it is delivered;
- ``corrupt``: probability that a received frame's data is garbled (one byte XOR 0xFF, or the
  length cut), as a frame that passed a broken transceiver would be;
- ``bus_off()``: from now on ``send`` raises :class:`can.CanOperationError` and nothing is
  received, as a controller in bus-off does; ``recover()`` undoes it;
- ``error_frames(n)``: the next ``n`` receives deliver error frames (what SocketCAN reports
  for bus errors: bit, stuff, CRC, ack), ahead of the real traffic.

Counters record what was injected, so tests can check that the HAL counted the same.
"""

from __future__ import annotations

import collections
import logging
import random
import time

import can

logger = logging.getLogger(__name__)

__all__ = ["FaultyBus"]


class FaultyBus(can.BusABC):
    """Fault-injecting wrapper around ``inner`` (module docstring)."""

    def __init__(self, inner: can.BusABC, *, drop: float = 0.0, delay_s: float = 0.0,
                 corrupt: float = 0.0, seed: int = 0, **kwargs):
        self.inner = inner
        self.drop = drop
        self.drop_ids: set[int] = set()
        self.delay_s = delay_s
        self.corrupt = corrupt
        self._rng = random.Random(seed)
        self._held: collections.deque[tuple[float, can.Message]] = collections.deque()
        self._bus_off = False
        self._error_frames_due = 0
        self.error_frames_injected = 0
        self.dropped = 0
        self.corrupted = 0
        self.delayed = 0
        self.send_errors = 0
        self.channel_info = f"faulty({getattr(inner, 'channel_info', '?')})"
        super().__init__(channel=None, **kwargs)

    def bus_off(self) -> None:
        self._bus_off = True

    def error_frames(self, n: int) -> None:
        self._error_frames_due += n

    def recover(self) -> None:
        self._bus_off = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._bus_off:
            self.send_errors += 1
            raise can.CanOperationError("bus-off: the controller stopped transmitting")
        self.inner.send(msg, timeout)

    def _garble(self, msg: can.Message) -> can.Message:
        data = bytearray(msg.data)
        if data and self._rng.random() < 0.5:
            data[self._rng.randrange(len(data))] ^= 0xFF
        else:
            data = data[: max(0, len(data) - 1 - self._rng.randrange(max(1, len(data))))]
        return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                           is_extended_id=msg.is_extended_id, timestamp=msg.timestamp,
                           is_error_frame=msg.is_error_frame, channel=msg.channel)

    def _recv_internal(self, timeout: float | None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._error_frames_due > 0:
                self._error_frames_due -= 1
                self.error_frames_injected += 1
                return can.Message(is_error_frame=True, arbitration_id=0x004,
                                   data=bytes(8), timestamp=time.time()), False
            now = time.monotonic()
            if self._held and self._held[0][0] <= now:
                return self._held.popleft()[1], False
            if self._bus_off:
                if deadline is not None and now >= deadline:
                    return None, False
                time.sleep(0.0005)
                continue
            wait = None if deadline is None else max(0.0, deadline - now)
            if self._held:
                due = self._held[0][0] - now
                wait = due if wait is None else min(wait, due)
            msg = self.inner.recv(wait)
            if msg is not None:
                if msg.arbitration_id in self.drop_ids:
                    self.dropped += 1
                elif self.drop and self._rng.random() < self.drop:
                    self.dropped += 1
                elif self.corrupt and self._rng.random() < self.corrupt:
                    self.corrupted += 1
                    return self._garble(msg), False
                elif self.delay_s > 0.0:
                    self.delayed += 1
                    self._held.append((time.monotonic() + self.delay_s, msg))
                else:
                    return msg, False
            if deadline is not None and time.monotonic() >= deadline and not (
                    self._held and self._held[0][0] <= time.monotonic()):
                return None, False

    def shutdown(self) -> None:
        try:
            self.inner.shutdown()
        finally:
            super().shutdown()
