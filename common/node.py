"""What the master and slave nodes share: the peer's input stream and the node housekeeping.

:class:`PeerInput` takes the newest peer sample from the Zenoh link once per cycle, validates
it (``common.messages.Receiver``), restarts the sequence filter when the peer's liveliness
token reappears, and measures the round-trip time from the echo fields (and, on one host, the
one-way latency from the send timestamp). :class:`NodeBase` holds the loop statistics cache,
the status cadence and the shutdown that turns the torque off.
"""

from __future__ import annotations

import logging

import numpy as np

from common.config import NodeConfig
from common.hal import Hal, LifecycleState
from common.messages import Receiver, StateMessage, round_trip_time_ns
from common.teleop import CouplingGains
from common.transport import Link, PeerEventKind

logger = logging.getLogger(__name__)

__all__ = ["PeerInput", "NodeBase"]


class PeerInput:
    """The peer's state stream as the loop sees it (module docstring)."""

    def __init__(self, link: Link, kind: type[StateMessage], dim: int, history: int = 4096):
        self.link = link
        self.receiver = Receiver(kind, dim=dim)
        self._rtt_ns = np.zeros(history, dtype=np.int64)
        self.rtt_count = 0

    def poll(self) -> tuple[int, int]:
        """Take the newest sample, if any. Returns (one-way ns, RTT ns), -1 where unknown.

        The one-way figure compares the peer's send clock with ours: meaningful only when both
        run on one host (one monotonic clock).
        """
        event = self.link.poll_peer_event()
        while event is not None:
            if event.kind is PeerEventKind.APPEARED:
                self.receiver.peer_restarted()
            event = self.link.poll_peer_event()
        item = self.link.poll()
        if item is None:
            return -1, -1
        data, t_rx = item
        msg = self.receiver.receive(data, t_rx)
        if msg is None:
            return -1, -1
        rtt = round_trip_time_ns(msg, t_rx)
        if rtt is None or rtt < 0:
            return t_rx - msg.t_ns, -1
        self._rtt_ns[self.rtt_count % self._rtt_ns.size] = rtt
        self.rtt_count += 1
        return t_rx - msg.t_ns, rtt

    @property
    def newest(self) -> StateMessage | None:
        return self.receiver.newest

    def rtt_percentiles(self) -> dict:
        n = min(self.rtt_count, self._rtt_ns.size)
        if n == 0:
            return {"samples": 0}
        window = self._rtt_ns[:n] / 1e3
        return {"samples": self.rtt_count, "p50_us": float(np.percentile(window, 50)),
                "p99_us": float(np.percentile(window, 99)), "max_us": float(window.max())}

    def counters(self) -> dict:
        """Receive counters, with the gaps split into superseded and lost in transit."""
        c = self.receiver.counters
        overwritten = self.link.states_overwritten
        return c.to_dict() | {
            # replaced in the mailbox by a newer sample before the loop polled: a gap in the
            # sequence that is not a loss in transit
            "superseded": overwritten,
            "lost_in_transit": max(0, c.lost - overwritten),
        }


class NodeBase:
    """Housekeeping shared by the master and slave nodes."""

    peer: PeerInput
    cycles: int

    def __init__(self, config: NodeConfig, hal: Hal, link: Link, clock) -> None:
        self.config, self.hal, self.link, self.clock = config, hal, link, clock
        c = config.control
        self.dt = c.period
        self.gains = CouplingGains(kp=c.kp, kd=c.kd, force_feedback=c.force_feedback,
                                   force_feedforward=c.force_feedforward)
        self.loop = None  # the RateLoop running this node, for its statistics
        self._stats_cycle = -1000
        self._stats_cache: dict = {}

    def loop_stats(self) -> dict:
        """Loop and RTT statistics, refreshed once a second (percentiles cost ~0.1 ms)."""
        if self.loop is not None and self.cycles - self._stats_cycle >= 1000:
            self._stats_cycle = self.cycles
            self._stats_cache = self.loop.stats().to_dict() | {
                "rtt": self.peer.rtt_percentiles()}
        return self._stats_cache

    def shutdown(self) -> None:
        """Torque off and close the HAL (safe to call more than once)."""
        try:
            if self.hal.state is LifecycleState.ACTIVE:
                self.hal.deactivate()
        finally:
            if self.hal.state is not LifecycleState.UNCONFIGURED:
                self.hal.cleanup()
