"""Master and slave processes over Zenoh on loopback: timing, latency, loss, compute per cycle.

Runs ``python -m sim demo``'s two processes for ``--seconds`` (default 60) at 1 kHz: the
operator drives the slave into the aluminum block and holds 4 N. From the two recordings:

- loop timing of each side: rate, start lateness p50/p99/max, cycles on time (< 500 us late),
  missed deadlines, overruns (cycles that took longer than the period);
- latency: RTT from the echo fields (p50/p99), one-way latency each way from the send
  timestamps (both processes share this host's monotonic clock), messages lost in transit and
  superseded (a newer one arrived before the loop polled);
- slave compute per cycle, by phase: HAL read, kinematics + receive + supervisor + law, MBFC,
  HAL write (the sim HAL integrates its 10 kHz plant here: on hardware this is the bus I/O),
  encode + publish;
- msgpack encode/decode cost of a 2-D state message, in-process.

``--realtime`` runs both loops SCHED_FIFO (priority 50) pinned to CPUs 1 (slave) and 0 (master);
it needs root or CAP_SYS_NICE.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from common.messages import Flags, MasterState, Mode, decode, encode, new_stream_id
from sim.demo import run_demo
from sim.experiments import json_safe

PHASES = ("HAL read", "kinematics+receive+supervisor+law", "MBFC", "HAL write (sim plant)",
          "encode+publish")


def codec_cost(calls: int = 20000) -> dict:
    msg = MasterState(stream_id=new_stream_id(), seq=1, t_ns=123456789, x=(0.1, -0.2),
                      xdot=(0.01, 0.02), force=(1.5, -2.0),
                      mode=Mode.ENGAGED, flags=Flags.DEADMAN | Flags.ENGAGE_REQUEST)
    data = encode(msg)
    enc, dec = np.empty(calls), np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter_ns()
        encode(msg)
        t1 = time.perf_counter_ns()
        decode(data, MasterState)
        t2 = time.perf_counter_ns()
        enc[i], dec[i] = t1 - t0, t2 - t1
    return {"bytes": len(data),
            "encode_us": {"p50": float(np.median(enc) / 1e3),
                          "p99": float(np.percentile(enc, 99) / 1e3)},
            "decode_us": {"p50": float(np.median(dec) / 1e3),
                          "p99": float(np.percentile(dec, 99) / 1e3)}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--realtime", action="store_true",
                        help="SCHED_FIFO 50 and CPU pinning for both loops")
    parser.add_argument("--out", default="out/bench-processes")
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args()
    extra_s, extra_m = [], []
    if args.realtime:
        extra_s = ["--realtime-priority", "50", "--cpu", "1"]
        extra_m = ["--realtime-priority", "50", "--cpu", "0"]
    out = Path(args.out)
    summary = run_demo(args.seconds, out, extra_slave=extra_s, extra_master=extra_m)
    slave = np.load(out / "slave.npz")
    engaged = slave["state"] == 1
    phases = slave["phase_ns"][engaged] / 1e3
    compute = slave["compute_ns"][engaged] / 1e3
    without_plant = compute - phases[:, 3]
    result = {
        "seconds": args.seconds,
        "realtime": args.realtime,
        "slave_loop": summary["slave_loop"],
        "master_loop": summary["master_loop"],
        "rtt_us": summary["rtt_us"],
        "one_way_us": summary["one_way_us"],
        "messages": summary["messages"],
        "slave_compute_us": {
            "total": {"p50": float(np.median(compute)), "p99": float(np.percentile(compute, 99))},
            "without_sim_plant": {"p50": float(np.median(without_plant)),
                                  "p99": float(np.percentile(without_plant, 99))},
            "phases": {name: {"p50": float(np.median(phases[:, i])),
                              "p99": float(np.percentile(phases[:, i], 99))}
                       for i, name in enumerate(PHASES)},
        },
        "codec": codec_cost(),
        "force_tracking_ratio": summary["force_tracking_ratio"],
    }
    for side in ("slave_loop", "master_loop"):
        lp = result[side]
        print(f"{side:<12} {lp['rate_hz']:.1f} Hz, lateness p50/p99/max {lp['lateness_p50_us']:.0f}"
              f"/{lp['lateness_p99_us']:.0f}/{lp['lateness_max_us']:.0f} us, on time "
              f"{100 * lp['on_time_fraction']:.2f} %, missed {lp['missed']}, "
              f"overruns {lp['overruns']}")
    for side, r in result["rtt_us"].items():
        print(f"RTT seen by {side:<7} p50/p99 {r['p50']:.0f}/{r['p99']:.0f} us")
    for way, r in result["one_way_us"].items():
        print(f"one-way {way:<16} p50/p99 {r['p50']:.0f}/{r['p99']:.0f} us")
    for side, c in result["messages"].items():
        print(f"{side:<16} accepted {c['accepted']}, lost in transit {c['lost_in_transit']}, "
              f"superseded {c['superseded']}, rejected {sum(c['rejected'].values())}")
    sc = result["slave_compute_us"]
    print(f"slave compute per engaged cycle p50/p99: {sc['total']['p50']:.0f}/"
          f"{sc['total']['p99']:.0f} us; without the sim plant {sc['without_sim_plant']['p50']:.0f}"
          f"/{sc['without_sim_plant']['p99']:.0f} us")
    for name, p in sc["phases"].items():
        print(f"  {name:<36} {p['p50']:7.1f} / {p['p99']:7.1f} us")
    codec = result["codec"]
    print(f"msgpack {codec['bytes']} B: encode p50 {codec['encode_us']['p50']:.1f} us, "
          f"decode p50 {codec['decode_us']['p50']:.1f} us")
    if args.json:
        Path(args.json).write_text(json.dumps(json_safe(result), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
