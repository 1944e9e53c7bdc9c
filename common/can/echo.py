"""Drop a bus's own frames coming back to it (python-can ``udp_multicast``).

IP multicast loops every datagram back to all sockets of the group on the host, the sender's
own included, and python-can 4.6's ``udp_multicast`` does not filter them
(``receive_own_messages=False`` is its default but is not applied on receive). A real CAN
controller does not hand its own frames back; an emulator that answered its own replies would
loop for ever. :class:`OwnEchoFilter` remembers what it sent (identifier and data) and drops
the same frames when they come back.
"""

from __future__ import annotations

import collections
import time

import can

__all__ = ["OwnEchoFilter"]


class OwnEchoFilter(can.BusABC):
    """``inner`` without the echoes of its own transmissions."""

    def __init__(self, inner: can.BusABC, memory: int = 4096):
        self.inner = inner
        self._pending: collections.Counter[tuple[int, bytes]] = collections.Counter()
        self._order: collections.deque[tuple[int, bytes]] = collections.deque()
        self._memory = memory
        self.echoes_dropped = 0
        self.channel_info = f"echo-filtered({getattr(inner, 'channel_info', '?')})"
        super().__init__(channel=None)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)
        key = (msg.arbitration_id, bytes(msg.data))
        self._pending[key] += 1
        self._order.append(key)
        if len(self._order) > self._memory:  # never came back: forget the oldest
            old = self._order.popleft()
            self._pending[old] -= 1
            if self._pending[old] <= 0:
                del self._pending[old]

    def _recv_internal(self, timeout: float | None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self.inner.recv(timeout)
            if msg is None:
                return None, False
            key = (msg.arbitration_id, bytes(msg.data))
            if self._pending.get(key, 0) > 0:
                self._pending[key] -= 1
                if self._pending[key] == 0:
                    del self._pending[key]
                try:
                    self._order.remove(key)
                except ValueError:
                    pass
                self.echoes_dropped += 1
                if deadline is not None:  # wait on for the rest of the caller's timeout
                    timeout = max(0.0, deadline - time.monotonic())
                continue
            return msg, False

    def fileno(self) -> int:
        """The inner bus's descriptor (for ``select``); its own echoes wake a waiter too."""
        return self.inner.fileno()

    def shutdown(self) -> None:
        try:
            self.inner.shutdown()
        finally:
            super().shutdown()
