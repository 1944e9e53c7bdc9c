"""Master and slave on two hosts: two network namespaces joined by a veth pair, each with its
own address, as on two machines. The test makes and removes its namespaces (root needed;
skipped with the reason otherwise). Every Zenoh session has multicast scouting off and an
explicit tcp endpoint on the veth addresses; nothing leaves the pair.

The link is cut for 0.5 s, shorter than Zenoh's lease: TCP then delivers what was queued in a
burst when the link returns. Those messages arrive now but are old, and neither side may take
them for fresh (freshness by the echo of one's own clock, ``docs/wire-format.md``).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.test_processes import ENGAGED, ROOT, wait_until

MASTER_ENGAGED = 1  # common.messages.Mode.ENGAGED, as the master records its mode


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


def _unavailable() -> str:
    if os.geteuid() != 0:
        return "needs root to make network namespaces"
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    probe = f"tp-probe-{os.getpid()}"
    result = _ip("netns", "add", probe, check=False)
    if result.returncode != 0:
        return f"cannot make a network namespace: {result.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return ""


class Hosts:
    """Two namespaces ``slave`` and ``master`` joined by a veth pair on a private /30."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 10000}"
        self.ns = {"slave": f"tp-s{tag}", "master": f"tp-m{tag}"}
        self.dev = {"slave": f"tps{tag}", "master": f"tpm{tag}"}
        octet = os.getpid() % 250 + 1
        self.addr = {"slave": f"10.203.{octet}.1", "master": f"10.203.{octet}.2"}
        for side in ("slave", "master"):
            _ip("netns", "add", self.ns[side])
        _ip("link", "add", self.dev["slave"], "type", "veth", "peer", "name", self.dev["master"])
        for side in ("slave", "master"):
            ns, dev = self.ns[side], self.dev[side]
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{self.addr[side]}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def run(self, side: str, argv: list[str], log: Path) -> subprocess.Popen:
        with log.open("w") as out:
            return subprocess.Popen(["ip", "netns", "exec", self.ns[side], *argv], cwd=ROOT,
                                    stdout=out, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL)

    def cut(self, seconds: float) -> tuple[int, int]:
        """Take the slave's end of the link down for ``seconds``; (down, up) monotonic ns."""
        _ip("-n", self.ns["slave"], "link", "set", self.dev["slave"], "down")
        t_down = time.monotonic_ns()
        time.sleep(seconds)
        _ip("-n", self.ns["slave"], "link", "set", self.dev["slave"], "up")
        return t_down, time.monotonic_ns()

    def remove(self) -> None:
        for ns in self.ns.values():
            _ip("netns", "del", ns, check=False)


@pytest.fixture
def hosts():
    reason = _unavailable()
    if reason:
        pytest.skip(reason)
    made = Hosts()
    yield made
    made.remove()


def test_a_burst_of_queued_messages_after_a_link_cut_never_couples_either_side(hosts, tmp_path):
    endpoint = f"tcp/{hosts.addr['slave']}:7447"
    common = ["--hal", "sim", "--duration", "30"]
    slave = hosts.run("slave", [sys.executable, "-m", "slave", *common, "--listen", endpoint,
                                "--record", str(tmp_path / "slave.npz")], tmp_path / "slave.log")
    procs = [slave]
    try:
        assert wait_until(lambda: "slave up" in (tmp_path / "slave.log").read_text(), 30.0)
        master = hosts.run("master", [sys.executable, "-m", "master", *common, "--connect",
                                      endpoint, "--record", str(tmp_path / "master.npz")],
                           tmp_path / "master.log")
        procs.append(master)
        assert wait_until(lambda: "-> engaged" in (tmp_path / "slave.log").read_text(), 30.0), \
            (tmp_path / "slave.log").read_text()
        time.sleep(0.7)
        t_down, t_up = hosts.cut(0.5)
        time.sleep(3.0)
        for p in (master, slave):
            p.send_signal(signal.SIGTERM)
            assert p.wait(timeout=15) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
    s, m = np.load(tmp_path / "slave.npz"), np.load(tmp_path / "master.npz")
    # both clocks are this machine's CLOCK_MONOTONIC (network namespaces share it)
    t_s, t_m = s["t_ns"], m["t_ns"]
    # the burst happened: after the link returned, the master took slave messages sent long
    # before (one-way time on one clock), as the slave took master messages
    queued_m = (t_m > t_up) & (m["oneway_ns"] > 200e6)
    queued_s = (t_s > t_up) & (s["oneway_ns"] > 200e6)
    assert queued_m.any() or queued_s.any(), "no queued burst: the cut did not exercise it"
    # the slave: out of ENGAGED within the watchdog of the cut, and engaged again only later,
    # on a fresh request (never on the old requests of the burst)
    after = t_s > t_down
    off = np.flatnonzero(after & (s["state"] != ENGAGED))[0]
    assert (t_s[off] - t_down) / 1e6 < 60
    again = np.flatnonzero((t_s > t_s[off]) & (s["state"] == ENGAGED))
    t_again = t_s[again[0]] if again.size else np.inf
    assert not np.any(queued_s & (s["state"] == ENGAGED) & (t_s < t_again))
    # the master: once decoupled by the cut, never coupled before the slave engaged again
    m_off = np.flatnonzero((t_m > t_down) & (m["mode"] != MASTER_ENGAGED))[0]
    early = (t_m > t_m[m_off]) & (t_m < t_again) & (m["mode"] == MASTER_ENGAGED)
    assert not early.any(), (t_m[early] - t_down) / 1e6
