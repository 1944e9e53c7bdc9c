"""``common.node.PeerInput``: what the loop takes from the link, and how old it is."""

from __future__ import annotations

from common.messages import MasterState, encode
from common.node import PeerInput

MS = 1_000_000


class FakeLink:
    """The link protocol PeerInput uses: a state filter, a newest-only mailbox, peer events."""

    def __init__(self) -> None:
        self.filter = None
        self.item = None
        self.states_overwritten = 0
        self.state_samples = 0
        self.state_filter_errors = 0

    def set_state_filter(self, state_filter) -> None:
        self.filter = state_filter

    def deliver(self, data: bytes, t_rx: int) -> None:
        self.state_samples += 1
        msg = self.filter(data, t_rx)
        if msg is not None:
            if self.item is not None:
                self.states_overwritten += 1
            self.item = (msg, t_rx)

    def poll(self):
        item, self.item = self.item, None
        return item

    def poll_peer_event(self):
        return None


def message(seq: int, t_ns: int) -> bytes:
    return encode(MasterState(stream_id=5, seq=seq, t_ns=t_ns, x=(0.0, 0.0), xdot=(0.0, 0.0),
                              force=(0.0, 0.0)))


def test_delay_excess_shows_queueing_whatever_the_clock_offset() -> None:
    link = FakeLink()
    peer = PeerInput(link, MasterState, 2)
    offset = 123_456_789_000  # the peer's clock is far from ours
    one_way = 300_000
    for k in range(100):  # steady traffic, 1 ms apart, with some jitter
        t_send = offset + k * MS
        link.deliver(message(k, t_send), t_send - offset + one_way + (k % 3) * 50_000)
        peer.poll()
        assert 0 <= peer.delay_excess <= 100_000
    # an outage of 0.5 s: the queued messages arrive together afterwards
    t_back = 100 * MS + 500 * MS
    for k in range(100, 105):
        link.deliver(message(k, offset + k * MS), t_back + (k - 100) * 10_000)
        peer.poll()
        assert peer.delay_excess > 400 * MS
    # fresh traffic again: the excess falls back to the jitter
    for k in range(600, 610):
        t_send = offset + k * MS
        link.deliver(message(k, t_send), t_send - offset + one_way)
        peer.poll()
    assert peer.delay_excess <= 100_000


def test_echo_age_and_counters() -> None:
    link = FakeLink()
    peer = PeerInput(link, MasterState, 2)
    assert peer.poll() == (-1, -1) and peer.round_trip_age_ns(10) is None
    link.deliver(message(1, 5), 100)
    link.deliver(message(2, 6), 101)  # supersedes 1 in the mailbox
    link.deliver(b"junk", 102)
    peer.poll()
    assert peer.newest.seq == 2 and peer.age_ns(111) == 10
    counters = peer.counters()
    assert counters["received"] == 3 and counters["accepted"] == 2
    assert counters["superseded"] == 1 and counters["taken"] == 1
    assert counters["rejected_total"] == 1 and counters["lost_in_transit"] == 0
