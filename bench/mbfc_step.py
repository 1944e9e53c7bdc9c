"""Cost of one MBFC step (M, C from Pinocchio, the velocity loop and the model update).

Robots: the 1-DOF linear axis, the paper's 2-DOF arm, Pinocchio's 6-DOF sample manipulator and
a 7-DOF chain built here (alternating z/y axes, 0.3 m links). Each is timed call by call with
``perf_counter_ns`` over random states; the figures are median, p99 and max in microseconds.

Then the start-up gain check of each robot (:func:`common.mbfc.check_gains`: ``lambda_min(M)``
over the joint range): wall-clock time per call, median and max of ``--check-repeats``, with the
``lambda_min`` found and the largest admissible ``kv`` at 1 ms.
"""

from __future__ import annotations

import argparse
import gc
import json
import time

import numpy as np
import pinocchio as pin

from common.mbfc import GAIN_SAFETY_MARGIN, ModelBasedForceController, min_mass_eigenvalue
from common.model import RobotModel, load


def chain_7dof() -> RobotModel:
    model = pin.Model()
    model.name = "chain_7dof"
    parent = 0
    for k in range(7):
        joint = pin.JointModelRZ() if k % 2 == 0 else pin.JointModelRY()
        offset = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.3 if k else 0.0]))
        parent = model.addJoint(parent, joint, offset, f"joint{k + 1}")
        link = pin.Inertia(2.0 - 0.2 * k, np.array([0, 0, 0.15]), np.diag([0.02, 0.02, 0.005]))
        model.appendBodyToJoint(parent, link, pin.SE3.Identity())
    model.addFrame(pin.Frame("tool", parent, 0, pin.SE3(np.eye(3), np.array([0, 0, 0.1])),
                             pin.FrameType.OP_FRAME))
    model.effortLimit = np.full(7, 50.0)
    model.velocityLimit = np.full(7, 3.0)
    return RobotModel(model, "tool", source="bench.chain_7dof")


def robots() -> dict[str, RobotModel]:
    return {
        "1-DOF linear_1dof": load("linear_1dof"),
        "2-DOF paper_2dof": load("paper_2dof"),
        "6-DOF pinocchio sample": RobotModel(pin.buildSampleModelManipulator(), source="sample"),
        "7-DOF chain": chain_7dof(),
    }


def time_step(robot: RobotModel, calls: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    ctrl = ModelBasedForceController(robot, epsilon=0.01, kv=30.0)
    n = robot.nv
    states = [(rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.normal(size=n),
               rng.normal(size=n)) for _ in range(256)]
    samples = np.empty(calls)
    for i in range(200):  # warm up
        q, v, td, te = states[i % 256]
        ctrl.step(q, v, td, te, 1e-3)
    gc.disable()
    try:
        for i in range(calls):
            q, v, td, te = states[i % 256]
            t0 = time.perf_counter_ns()
            ctrl.step(q, v, td, te, 1e-3)
            samples[i] = time.perf_counter_ns() - t0
    finally:
        gc.enable()
    us = samples / 1e3
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "calls": calls}


def time_check(robot: RobotModel, repeats: int) -> dict:
    """The gain check's cost: min_mass_eigenvalue is all of check_gains' work."""
    seconds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        lam, q = min_mass_eigenvalue(robot)
        seconds.append(time.perf_counter() - t0)
    return {"median_ms": 1e3 * float(np.median(seconds)), "max_ms": 1e3 * float(max(seconds)),
            "lambda_min": lam, "at_q": q.tolist(),
            "max_kv_at_1ms": (1 - GAIN_SAFETY_MARGIN) * lam / 1e-3, "repeats": repeats}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--calls", type=int, default=20000)
    parser.add_argument("--check-repeats", type=int, default=5)
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args()
    results = {}
    print(f"{'robot':<26} {'median':>9} {'p99':>9} {'max':>9}   (us per MBFC step)")
    for name, robot in robots().items():
        r = time_step(robot, args.calls)
        results[name] = r
        print(f"{name:<26} {r['median_us']:>9.1f} {r['p99_us']:>9.1f} {r['max_us']:>9.1f}")
    print(f"\n{'robot':<26} {'median':>9} {'max':>9} {'lambda_min':>11} {'max kv':>8}"
          "   (gain check, ms; kg m^2; N m s/rad at 1 ms)")
    for name, robot in robots().items():
        r = time_check(robot, args.check_repeats)
        results[name]["gain_check"] = r
        print(f"{name:<26} {r['median_ms']:>9.1f} {r['max_ms']:>9.1f} {r['lambda_min']:>11.4g} "
              f"{r['max_kv_at_1ms']:>8.3g}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
