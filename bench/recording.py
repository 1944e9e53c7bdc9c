"""What recording costs the 1 kHz loop: record off, ``.npz``, MCAP, MCAP + live view.

The shipped slave and master nodes run in lockstep (``sim.lockstep``: one process, both nodes,
the impact experiment on aluminum) paced in real time by the nodes' own
:class:`~common.rtloop.RateLoop` at 1 kHz, with each node's :class:`~common.recording.Recording`
attached as ``python -m slave/master --record/--live`` attach it. Both nodes' writer threads
share this one process's GIL with both loops, so this is more contention than one node per
process sees (pessimistic). For the live mode a viewer runs in another process: a
``foxglove.sdk.v1`` WebSocket client subscribed to every channel, counting what it receives.

Per mode, per run (the modes interleaved, ``--runs`` times):

- the hand-over itself: the time of each ``Recording.add`` call (p50/p99/max, us), the figure
  the budget is stated for;
- the paced loop: compute per tick (both nodes' steps) p50/p99, start lateness p50/p99, late
  and missed deadlines (counted, not inferred), against the record-off floor of the same run
  as a ratio;
- cycles dropped by the recorder (must be 0), and the machine's foreign CPU load during the
  run (``/proc/stat`` less this process and the viewer);
- and, apart, the writer thread's work per cycle (encode and log every topic of one node's
  cycle): a lockstep run's cycles queued, then drained at once and timed (per node, us).

    python bench/recording.py [--runs 3] [--seconds 4] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cpu_load import ForeignLoad, process_ticks  # noqa: E402

from common.config import NodeConfig  # noqa: E402
from common.recording import Recording, RecordingOptions  # noqa: E402
from common.rtloop import RateLoop  # noqa: E402
from sim.config import ExperimentConfig, NetworkConfig  # noqa: E402
from sim.hal import SimMasterHal, SimSlaveHal  # noqa: E402
from sim.lockstep import Lockstep  # noqa: E402

MODES = ("off", "npz", "mcap", "mcap+live")

VIEWER = r"""
import asyncio, json, signal, sys
import websockets
count = 0
async def main(port):
    global count
    async with websockets.connect(f"ws://127.0.0.1:{port}",
                                  subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
        subs = []
        while True:
            frame = await ws.recv()
            if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
                for ch in json.loads(frame)["channels"]:
                    subs.append({"id": len(subs), "channelId": ch["id"]})
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                print("subscribed", len(subs), flush=True)
            elif isinstance(frame, bytes):
                count += 1
signal.signal(signal.SIGTERM, lambda *a: (print("received", count, flush=True), sys.exit(0)))
asyncio.run(main(int(sys.argv[1])))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class TimedRecording(Recording):
    """A Recording that times each hand-over (preallocated, ns)."""

    def __init__(self, *args, capacity: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.add_ns = np.zeros(capacity, dtype=np.int64)
        self.calls = 0

    def add(self, **values) -> None:
        t = time.perf_counter_ns()
        super().add(**values)
        if self.calls < self.add_ns.size:
            self.add_ns[self.calls] = time.perf_counter_ns() - t
        self.calls += 1


def run_once(mode: str, seconds: float, tmp: Path) -> dict:
    world = ExperimentConfig()
    node = NodeConfig(law="position-position", mbfc=True)
    pair = Lockstep(node, SimSlaveHal(node, environment="aluminum", seed=1, world=world),
                    SimMasterHal(node, world=world), NetworkConfig(delay_ms=0.5), 2)
    cycles = int(seconds * 1000) + 100
    recs, viewer = [], None
    offset = time.time_ns() - time.monotonic_ns()
    if mode != "off":
        for side, n in (("slave", pair.slave), ("master", pair.master)):
            path = None if mode == "live" else str(tmp / f"{side}-{mode.split('+')[0]}."
                                                         f"{'npz' if mode == 'npz' else 'mcap'}")
            live = None
            if mode == "mcap+live":
                live = _free_port()
            options = RecordingOptions(path=path, live_port=live, log_time_offset_ns=offset)
            rec = TimedRecording(side, n.record_topics, options, 1e-3, capacity=cycles)
            n.recorder = rec
            recs.append(rec)
            if live is not None and side == "slave":
                viewer = subprocess.Popen([sys.executable, "-c", VIEWER, str(live)],
                                          stdout=subprocess.PIPE, text=True)
                viewer.stdout.readline()  # subscribed
    pair.start()
    loop = RateLoop(lambda i, t: pair.step(), 1e-3, history=cycles, spin_s=50e-6)
    load = ForeignLoad([] if viewer is None else [viewer.pid])
    self0 = process_ticks()
    stats = loop.run(duration_s=seconds)
    load.stop()
    self1 = process_ticks()
    pair.close()
    received = None
    if viewer is not None:
        viewer.send_signal(signal.SIGTERM)
        out = viewer.communicate(timeout=10)[0].split()
        received = int(out[-1]) if out else 0
    for rec in recs:
        rec.close()
    add_us = np.concatenate([r.add_ns[: min(r.calls, r.add_ns.size)] for r in recs]) / 1e3 \
        if recs else np.zeros(0)
    window = min(stats.cycles, cycles)
    compute = loop._compute_ns[:window] / 1e3
    lateness = loop._lateness_ns[:window] / 1e3
    return {
        "mode": mode, "cycles": stats.cycles, "late": stats.late, "missed": stats.missed,
        "overruns": stats.overruns,
        "compute_p50_us": float(np.percentile(compute, 50)),
        "compute_p99_us": float(np.percentile(compute, 99)),
        "lateness_p50_us": float(np.percentile(lateness, 50)),
        "lateness_p99_us": float(np.percentile(lateness, 99)),
        "add_p50_us": float(np.percentile(add_us, 50)) if add_us.size else 0.0,
        "add_p99_us": float(np.percentile(add_us, 99)) if add_us.size else 0.0,
        "add_max_us": float(add_us.max()) if add_us.size else 0.0,
        "dropped": sum(r.dropped for r in recs),
        "written": sum(r.written for r in recs),
        "live_received": received,
        "foreign_load_cpus": load.cores,
        # this process's CPU (loops, plant simulation and writer threads) per tick
        "process_cpu_us_per_tick": (self1 - self0) / os.sysconf("SC_CLK_TCK") * 1e6
        / max(1, stats.cycles),
    }


def writer_cost(mode: str, cycles: int, tmp: Path) -> dict:
    """The writer thread's time per cycle, per node: ``cycles`` queued, drained at once."""
    world = ExperimentConfig()
    node = NodeConfig(law="position-position", mbfc=True)
    pair = Lockstep(node, SimSlaveHal(node, environment="aluminum", seed=1, world=world),
                    SimMasterHal(node, world=world), NetworkConfig(delay_ms=0.5), 2)
    recs = {}
    for side, n in (("slave", pair.slave), ("master", pair.master)):
        suffix = "npz" if mode == "npz" else "mcap"
        options = RecordingOptions(path=str(tmp / f"w-{side}.{suffix}"),
                                   live_port=_free_port() if mode == "mcap+live" else None,
                                   queue_cycles=cycles + 10, flush_interval_s=3600.0)
        recs[side] = n.recorder = Recording(side, n.record_topics, options, 1e-3)
    pair.start()
    for _ in range(cycles):
        pair.step()
    pair.close()
    out = {"mode": mode}
    for side, rec in recs.items():
        t = time.perf_counter_ns()
        rec._drain()
        out[f"{side}_us_per_cycle"] = (time.perf_counter_ns() - t) / 1e3 / cycles
        rec.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory(prefix="twoport-bench-rec-") as tmp:
        for run in range(args.runs):
            for mode in MODES:
                r = run_once(mode, args.seconds, Path(tmp))
                r["run"] = run
                results.append(r)
                print(f"run {run} {mode:<9} compute p50/p99 {r['compute_p50_us']:6.1f}/"
                      f"{r['compute_p99_us']:6.1f} us, lateness p50/p99 "
                      f"{r['lateness_p50_us']:5.1f}/{r['lateness_p99_us']:6.1f} us, late "
                      f"{r['late']}, missed {r['missed']}, hand-over p50/p99/max "
                      f"{r['add_p50_us']:.1f}/{r['add_p99_us']:.1f}/{r['add_max_us']:.0f} us, "
                      f"process CPU {r['process_cpu_us_per_tick']:.0f} us/tick, "
                      f"dropped {r['dropped']}, live msgs {r['live_received']}, "
                      f"foreign load {r['foreign_load_cpus']:.2f} CPUs", flush=True)
        writer = []
        for run in range(args.runs):
            for mode in MODES[1:]:
                with ForeignLoad() as load:
                    w = writer_cost(mode, 3000, Path(tmp))
                w["foreign_load_cpus"] = load.cores
                w["run"] = run
                writer.append(w)
    print("\nwriter thread per node and cycle (us), median [min..max] over runs:")
    for mode in MODES[1:]:
        rows = [w for w in writer if w["mode"] == mode]
        cells = []
        for key in ("slave_us_per_cycle", "master_us_per_cycle", "foreign_load_cpus"):
            v = [w[key] for w in rows]
            cells.append(f"{key.removesuffix('_us_per_cycle')} {statistics.median(v):.1f} "
                         f"[{min(v):.1f}..{max(v):.1f}]")
        print(f"  {mode:<9} " + ", ".join(cells))
    print("\nper mode, median over runs [min..max]; ratio to record-off in the same run:")
    for mode in MODES:
        rows = [r for r in results if r["mode"] == mode]
        ratios = [r["compute_p50_us"] / next(o["compute_p50_us"] for o in results
                                             if o["mode"] == "off" and o["run"] == r["run"])
                  for r in rows]

        def span(key, rows=rows):
            v = [r[key] for r in rows]
            return f"{statistics.median(v):.1f} [{min(v):.1f}..{max(v):.1f}]"

        ratio = f"x{statistics.median(ratios):.2f} [{min(ratios):.2f}..{max(ratios):.2f}]"
        print(f"  {mode:<9} compute p50 {span('compute_p50_us')} us ({ratio}), p99 "
              f"{span('compute_p99_us')} us; process CPU {span('process_cpu_us_per_tick')} "
              f"us/tick; "
              f"lateness p99 {span('lateness_p99_us')} us; missed {span('missed')}; hand-over "
              f"p50 {span('add_p50_us')} p99 {span('add_p99_us')} us; dropped "
              f"{sum(r['dropped'] for r in rows)}; foreign load {span('foreign_load_cpus')} CPUs")
    if args.json:
        Path(args.json).write_text(json.dumps({"paced": results, "writer": writer}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
