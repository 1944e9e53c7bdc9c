"""The floor of the 1 kHz exchange: two minimal Python processes over Zenoh, nothing else.

What ``python -m slave`` and ``python -m master`` do with the network and the clock, and
nothing of what they compute: each side runs the project's deadline loop
(``common.rtloop.RateLoop``, the same spin and GC handling, the same interpreter switch
interval), opens a Zenoh session with the project's settings (``common.transport``: peer
mode, multicast and gossip scouting off, one explicit ``tcp/127.0.0.1`` endpoint, the state
publisher express at priority REAL_TIME with congestion DROP, the subscriber callback on the
link's own thread with ``indirect=False``), keeps the newest peer sample in the project's
single-slot mailbox (``common.transport._Mailbox``) and, every cycle, takes it and publishes one
message of a real state message's size (:data:`MESSAGE_BYTES`, an encoded 2-D
``SlaveState``). The message carries its sequence number and send time (the first
16 bytes), nothing is validated or decoded beyond that.

Real-time settings are applied as the nodes apply them (``common.rtloop.configure_realtime``,
before the session opens, so Zenoh's threads inherit them).

Run by ``bench/processes.py``; on its own::

    python bench/floor.py slave --endpoint tcp/127.0.0.1:7461 --seconds 5 --out s.npz &
    python bench/floor.py master --endpoint tcp/127.0.0.1:7461 --seconds 5 --out m.npz

Each side measures ``--seconds`` from :data:`WARMUP_S` after the first peer message it receives
(deadlines, latency and messages lost in transit), then saves, per cycle:
its deadline, start lateness and step time, and the one-way latency of the peer message taken
(-1 when none was new), with the counters (received, lost in transit, superseded).
"""

from __future__ import annotations

import argparse
import logging
import struct
import sys
import time

import numpy as np
import zenoh

from common import cli
from common.messages import Flags, Mode, SlaveState, encode, new_stream_id
from common.process import GIL_SWITCH_INTERVAL_S
from common.rtloop import RateLoop, configure_realtime, pin_calling_thread
from common.transport import Side, ZenohSettings, _Mailbox

logger = logging.getLogger(__name__)



def state_message_bytes() -> int:
    """The size of an encoded 2-D ``SlaveState`` as a run sends it: 64-bit stream id and
    timestamps, a sequence number in the thousands, an echo held a few hundred us, every
    float a float64 (MessagePack's integer widths vary: ``bench/processes.py`` prints the size
    of messages rebuilt from a run's recording)."""
    now = time.monotonic_ns()
    msg = SlaveState(stream_id=new_stream_id(), seq=12_345, t_ns=now, x=(0.41, -0.05),
                     xdot=(0.012, -0.003), force=(-3.98, 0.07), mode=Mode.ENGAGED,
                     flags=Flags.TORQUE_ON, echo_seq=12_301, echo_t_ns=now - 600_000,
                     echo_hold_ns=412_000, energy_out_J=0.0123, energy_passed_J=0.0456)
    return len(encode(msg))


MESSAGE_BYTES = state_message_bytes()

WARMUP_S = 1.0  # from the first peer message to the measured window: the link's start-up
HEADER = struct.Struct("<QQ")  # seq, send time (monotonic ns)
KEYS = {Side.MASTER: "floor/master/state", Side.SLAVE: "floor/slave/state"}


class FloorNode:
    """One side of the floor exchange (module docstring)."""

    def __init__(self, side: Side, session: zenoh.Session, capacity: int):
        self.mailbox = _Mailbox()
        self._buffer = bytearray(MESSAGE_BYTES)
        self.publisher = session.declare_publisher(
            KEYS[side], express=True, priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP)
        self.subscriber = session.declare_subscriber(
            KEYS[side.peer], zenoh.handlers.Callback(self._on_sample, indirect=False))
        self.seq = 0
        self.peer_seq = -1
        self.lost = 0
        self.first_rx_ns: int | None = None
        self.deadline_ns = np.zeros(capacity, dtype=np.int64)
        self.lateness_ns = np.zeros(capacity, dtype=np.int64)
        self.step_ns = np.zeros(capacity, dtype=np.int64)
        self.oneway_ns = np.full(capacity, -1, dtype=np.int64)
        self.n = 0
        self.loop: RateLoop | None = None
        self.seconds = 0.0
        self.done = False  # the measured window is over
        self.busy_ns = 0  # --busy-us: a busy wait in each step, standing in for a node's compute

    def _on_sample(self, sample: zenoh.Sample) -> None:
        t_rx = time.monotonic_ns()
        data = sample.payload.to_bytes()
        seq = HEADER.unpack_from(data)[0]  # lost in transit: gaps among the samples received
        if self.peer_seq >= 0 and self.measuring(t_rx):
            self.lost += max(0, seq - self.peer_seq - 1)
        self.peer_seq = seq
        self.mailbox.put(data, t_rx)

    def measuring(self, t_ns: int) -> bool:
        """Whether ``t_ns`` is in the measured window: ``seconds`` from ``WARMUP_S`` after the
        first peer message (the messages of the link's first moments are not counted, as the
        nodes' are not: they take none before their loop starts)."""
        first = self.first_rx_ns
        if first is None:
            return False
        start = first + round(WARMUP_S * 1e9)
        return start <= t_ns < start + round(self.seconds * 1e9)

    def step(self, _cycle: int, t_deadline_ns: int) -> None:
        t_start = time.monotonic_ns()
        item = self.mailbox.take()
        oneway = -1
        if item is not None:
            data, t_rx = item
            _, t_sent = HEADER.unpack_from(data)
            oneway = t_rx - t_sent
            if self.first_rx_ns is None:
                self.first_rx_ns = t_rx
        if self.busy_ns:  # stand-in compute, before the publish as in the nodes' cycle
            until = t_start + self.busy_ns
            while time.monotonic_ns() < until:
                pass
        HEADER.pack_into(self._buffer, 0, self.seq, time.monotonic_ns())
        self.publisher.put(bytes(self._buffer))
        self.seq += 1
        if self.first_rx_ns is None or self.done:
            return
        if not self.measuring(t_deadline_ns):
            if t_deadline_ns > self.first_rx_ns + round(WARMUP_S * 1e9):  # the window is over
                self.done = True
                self.loop.stop()
            return
        i = self.n
        if i < self.deadline_ns.size:
            self.deadline_ns[i] = t_deadline_ns
            self.lateness_ns[i] = t_start - t_deadline_ns
            self.oneway_ns[i] = oneway
            self.step_ns[i] = time.monotonic_ns() - t_start
            self.n = i + 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("side", choices=[s.value for s in Side])
    parser.add_argument("--endpoint", required=True, help="tcp/127.0.0.1:PORT (the slave "
                        "listens on it, the master connects)")
    parser.add_argument("--seconds", type=float, default=20.0,
                        help="measured time from the first peer message (s)")
    parser.add_argument("--out", required=True, help="per-cycle data (.npz)")
    cli.add_realtime_arguments(parser, io_cpu=True)  # as the nodes take them
    parser.add_argument("--spin-us", type=float, default=50.0)
    parser.add_argument("--busy-us", type=float, default=0.0,
                        help="busy-wait this long in each step before publishing: the floor with "
                        "a node's compute time, without its code (default 0)")
    args = parser.parse_args(argv)
    if (problem := cli.realtime_arguments_error(args)):
        parser.error(problem)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s floor %(message)s")
    side = Side(args.side)
    listen = (args.endpoint,) if side is Side.SLAVE else ()
    connect = (args.endpoint,) if side is Side.MASTER else ()
    settings = ZenohSettings.for_side(side, listen=listen, connect=connect)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    configure_realtime(priority=args.realtime_priority, lock_memory=args.lock_memory,
                       cpus=args.io_cpu or args.cpu)
    session = zenoh.open(settings.to_config())
    try:
        node = FloorNode(side, session, capacity=int(args.seconds * 1000) + 2000)
        node.seconds = args.seconds
        node.busy_ns = round(args.busy_us * 1e3)
        loop = RateLoop(node.step, 0.001, history=2000, spin_s=args.spin_us * 1e-6)
        node.loop = loop
        if args.io_cpu:  # as the nodes: the loop alone on its CPU, the session's threads not
            pin_calling_thread(args.cpu)
        print(f"floor {side.value} up", flush=True)
        # a backstop: a peer that never comes must not leave the process running
        stats = loop.run(duration_s=args.seconds + WARMUP_S + 60.0)
        # the peer measures for as long: keep answering it until it has its window too
        linger = RateLoop(node.step, 0.001, history=2000, spin_s=args.spin_us * 1e-6)
        node.loop = linger
        linger.run(duration_s=1.0)
        n = node.n
        np.savez(args.out, deadline_ns=node.deadline_ns[:n], lateness_ns=node.lateness_ns[:n],
                 step_ns=node.step_ns[:n], oneway_ns=node.oneway_ns[:n],
                 received=node.mailbox.received, superseded=node.mailbox.overwritten,
                 lost=node.lost, missed_by_loop=stats.missed)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
