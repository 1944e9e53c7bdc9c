"""The impact demo with the slave on the CAN HAL against the emulated devices, and on the sim HAL.

``python bench/can_teleop.py [--runs 3] [--duration 4] [--config FILE]`` (as root: the CAN
runs use ``udp_multicast`` in a private network namespace) runs ``python -m sim demo`` and
``python -m sim demo --slave-hal can`` ``--runs`` times each and prints, per backend, the median
and the range over the runs of: force tracking, steady contact and operator force, RMS position
error, contact stability (runs stable / runs), the slave loop's rate and deadlines met (a
skipped deadline missed), and the CAN HAL's missed replies per cycle.

On the CAN side the emulated plant advances one control period per SYNC, so when the slave
loop cannot keep its rate the slave's world runs slower than the master's: the rate is part of
the result.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sim.demo import run_demo

ROWS = (("force tracking F_e/F_h", "force_tracking_ratio", "{:.3f}"),
        ("steady contact force (N)", "steady_contact_force_N", "{:.2f}"),
        ("steady operator force (N)", "steady_operator_force_N", "{:.2f}"),
        ("RMS position error (mm)", "rms_position_error_mm", "{:.2f}"),
        ("peak contact force (N)", "peak_contact_force_N", "{:.1f}"),
        ("slave loop rate (Hz)", "slave_rate_hz", "{:.0f}"),
        ("slave deadlines met (%)", "slave_on_time_pct", "{:.1f}"),
        ("CAN missed replies per cycle", "missed_per_cycle", "{:.4f}"))


def one_run(slave_hal: str, duration: float, config: str | None) -> dict:
    s = run_demo(duration, None, slave_hal=slave_hal, config=config)
    loop = s["slave_loop"]
    return {**{k: s[k] for k in ("force_tracking_ratio", "steady_contact_force_N",
                                 "steady_operator_force_N", "rms_position_error_mm",
                                 "peak_contact_force_N", "contact_stable")},
            "slave_rate_hz": loop["rate_hz"], "slave_on_time_pct": 100 * loop["on_time_fraction"],
            "missed_per_cycle": s["slave_hal_status"].get("missed_replies", 0) / loop["cycles"],
            "faults": [e["reason"] for e in s["supervisor_events"] if e["to"] == "fault"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--duration", type=float, default=4.0)
    parser.add_argument("--config", help="node config for every process (e.g. [control] period)")
    parser.add_argument("--json", help="also write every run's figures to this file")
    args = parser.parse_args()
    if args.runs < 1:
        parser.error("--runs must be >= 1")
    from common.can import netns

    if not netns.loopback_only():
        reason = netns.unavailable_reason()
        if reason:
            raise SystemExit(f"the CAN runs need a private network namespace: {reason}")
        import subprocess
        import sys

        argv = [sys.executable, str(Path(__file__).resolve()), *sys.argv[1:]]
        return subprocess.run(netns.command_in_private_namespace(argv)).returncode
    results = {hal: [one_run(hal, args.duration, args.config) for _ in range(args.runs)]
               for hal in ("sim", "can")}
    print(f"impact demo (PP + MBFC, aluminum), {args.runs} runs of {args.duration:g} s each"
          + (f", config {args.config}" if args.config else "") + ": median [min, max]")
    print(f"  {'':30s} {'--hal sim':>24s} {'--hal can':>24s}")
    for label, key, fmt in ROWS:
        cells = []
        for hal in ("sim", "can"):
            v = np.array([r[key] for r in results[hal]], dtype=float)
            cells.append(f"{fmt.format(np.median(v))} [{fmt.format(v.min())}, "
                         f"{fmt.format(v.max())}]")
        print(f"  {label:30s} {cells[0]:>24s} {cells[1]:>24s}")
    stable = [f"{sum(r['contact_stable'] for r in results[h])}/{args.runs}" for h in ("sim", "can")]
    print(f"  {'contact stable (runs)':30s} {stable[0]:>24s} {stable[1]:>24s}")
    faults = [f for h in results for r in results[h] for f in r["faults"]]
    print(f"  faults: {faults or 'none'}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
