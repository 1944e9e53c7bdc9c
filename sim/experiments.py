"""Lockstep experiments: the paper's section 5 impact matrix, on a simulated clock.

One process, deterministic from a seed, runs per 1 ms tick: the slave half of the teleoperation
law and (optionally) MBFC on what the slave's sensors report, a simulated network each way, the
master half, the master device with its operator, and the slave plant. The matrix is
{position-position, four-channel} x {without, with MBFC} x {foam, aluminum}, 5 s each.

Metrics of each run (all from ground truth, not from what the controllers see):

``force_tracking_ratio``
    mean |F_e| / mean |F_h| along the impact direction over the last 1 s.
``rms_position_error_mm``
    RMS over the last 2.5 s of the coupling error ``(x_m - x_m0) - (x_s - x_s0)`` (task axes).
``contact_stable``
    after the first contact, from 0.5 s on to the end: the tool never leaves the wall, and the
    force's fluctuation about its 50 ms moving average has an RMS below
    ``0.1 * mean force + 0.2 N`` (no sustained bouncing or chatter).
``peak_contact_force_N``
    the largest contact force of the run.
``free_space_operator_force_N``
    mean operator force along -x while the operator's set point moves at constant speed before
    impact (from the end of the speed ramp + 0.2 s to 50 ms before contact).
``min_slave_port_energy_J``
    minimum over time of ``E(t) = int (F_d^T x_a' - F_e^T x_e') dt`` (eq. 5), the energy that
    flowed into the slave 2-port; it goes negative only if the slave generates energy.

Before any run with MBFC the gain is checked against MBFC's discrete bound
(:func:`common.mbfc.check_gains`, ``K_v dt < lambda_min(M)``): a gain that breaks it is refused
with :class:`~common.config.ConfigError`. A run whose torque command or recorded state stops
being finite has diverged: it raises :class:`RunFailed` rather than report a table of NaN.

With ``jobs > 1`` the runs go to worker processes that ignore SIGINT (a Ctrl-C reaches the
whole process group; the parent decides) and are terminated when the parent is interrupted.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import multiprocessing
import signal
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import model as robot_model
from common.mbfc import ModelBasedForceController, check_gains
from common.process import STOP_SIGNALS, worker_ignores_stop_signals
from common.teleop import CouplingGains, PeerSignals, make_law
from sim.config import ExperimentConfig
from sim.master_device import MasterDevice, Operator
from sim.network import SimulatedLink
from sim.plant import SlavePlant

logger = logging.getLogger(__name__)

__all__ = ["RunSpec", "RunResult", "RunFailed", "check_experiment_gains", "run_one",
           "run_matrix", "write_outputs", "matrix_specs"]


class RunFailed(RuntimeError):
    """A run diverged: a torque command or a recorded state became NaN or infinite."""

TRACE_FIELDS = (
    "t",  # time (s)
    "F_e",  # true contact force along the impact direction (-x), N
    "F_e_measured",  # the force the slave's sensor reports along -x (tared), N
    "F_h",  # operator force on the handle along -x, N
    "neg_F_cm",  # -F_cm along -x, N (what the paper plots as the felt force)
    "x_s",  # slave tool x, relative to its start, m
    "x_m",  # master x mapped into slave coordinates (x_m - x_m0), m
    "e_norm",  # |coupling error| over the task axes, m
    "slave_port_energy",  # E(t) of eq. 5, J
    "in_contact",  # 1 while the tool penetrates the wall
)


@dataclass(frozen=True)
class RunSpec:
    architecture: str
    mbfc: bool
    environment: str

    def describe(self) -> str:
        return f"{self.architecture}, MBFC {'on' if self.mbfc else 'off'}, {self.environment}"


@dataclass
class RunResult:
    spec: RunSpec
    metrics: dict
    traces: dict[str, np.ndarray]
    wall_x: float  # wall surface relative to the tool's start (m)
    elapsed_s: float  # wall-clock time the run took (not part of summary.json)


def matrix_specs(config: ExperimentConfig) -> list[RunSpec]:
    return [
        RunSpec(a, m, e)
        for a in config.architectures
        for m in config.mbfc
        for e in config.environments
    ]


def check_experiment_gains(config: ExperimentConfig) -> float | None:
    """MBFC's gain check (:func:`common.mbfc.check_gains`) for the slave robot of ``config``,
    if any run of the matrix uses MBFC; returns ``lambda_min(M)`` (or ``None``).

    Raises:
        ConfigError: ``control.kv`` breaks ``K_v dt < lambda_min(M)``.
        common.model.ModelError: the robot cannot be loaded.
    """
    if True not in config.mbfc:
        return None
    c = config.control
    model = robot_model.load(config.slave.robot)
    return check_gains(model, c.kv, c.period, robot=config.slave.robot, epsilon=c.epsilon)


def _run_seed(config: ExperimentConfig, spec: RunSpec) -> np.random.SeedSequence:
    """A seed per run, from the config seed and the run's identity (not its order)."""
    key = f"{spec.architecture}|{spec.mbfc}|{spec.environment}".encode()
    return np.random.SeedSequence([config.seed, *key])


def run_one(config: ExperimentConfig, spec: RunSpec, hal: str = "sim") -> RunResult:
    """Run one experiment of the matrix and compute its metrics.

    ``hal="can"`` puts the slave behind the CAN HAL and the emulated devices of
    ``sim/hardware/paper_2dof.toml`` (:mod:`sim.can_devices.lockstep`) instead of reading and
    commanding the plant directly.

    Raises:
        ConfigError: MBFC's gain check refuses ``control.kv`` (:func:`check_experiment_gains`).
        RunFailed: the run diverged (a non-finite torque command or state).
    """
    if spec.mbfc:
        check_experiment_gains(config)
    started = time.perf_counter()
    c = config.control
    period = c.period
    period_ns = round(period * 1e9)
    n_ticks = round(config.duration / period)
    seeds = _run_seed(config, spec).spawn(3)
    sensor_rng, m2s_rng, s2m_rng = (np.random.default_rng(s) for s in seeds)

    slave_model = robot_model.load(config.slave.robot)
    plant = SlavePlant(
        slave_model.clone(), config.slave, config.environment_presets[spec.environment],
        period, sensor_rng,
    )
    io = plant
    if hal == "can":
        from common.config import NodeConfig
        from sim.can_devices.lockstep import DEFAULT_HARDWARE, CanPlantIO

        node = NodeConfig(robot=config.slave.robot, task_axes=config.slave.task_axes,
                          control=config.control)
        io = CanPlantIO(plant, node, DEFAULT_HARDWARE, slave_model.joint_names)
    elif hal != "sim":
        raise ValueError(f"hal must be 'sim' or 'can', got {hal!r}")
    try:
        return _run(config, spec, plant, io, slave_model, period, period_ns, n_ticks, m2s_rng,
                    s2m_rng, started)
    finally:
        if io is not plant:
            io.close()


def _run(config, spec, plant, io, slave_model, period, period_ns, n_ticks, m2s_rng, s2m_rng,
         started) -> RunResult:
    c = config.control
    axes = list(config.slave.task_axes)
    m = len(axes)
    gains = CouplingGains(kp=c.kp, kd=c.kd, force_feedback=c.force_feedback,
                          force_feedforward=c.force_feedforward)
    master_half, slave_half = make_law(spec.architecture, gains)
    mbfc = None
    if spec.mbfc:
        mbfc = ModelBasedForceController(
            slave_model, epsilon=c.epsilon, kv=c.kv, torque_limit=io.torque_limit,
            allow_nonpositive_epsilon=True,
        )
    m2s = SimulatedLink(config.network, m2s_rng)
    s2m = SimulatedLink(config.network, s2m_rng)

    x_m0 = np.zeros(m)
    operator = Operator(config.operator, x_m0)
    device = MasterDevice(config.master, operator, x_m0, period)

    # Tare the F/T sensor at rest, out of contact, before engaging (as the slave node does).
    tare = np.zeros(3)
    if config.slave.force_sensor.tare:
        samples = [io.read().wrench_sensor[:3] for _ in range(50)]
        tare = np.mean(samples, axis=0)
    reading = io.read()
    x_s0 = slave_model.tool_position(reading.q)[axes]
    x_s0_true = plant.truth.tool_position.copy()
    master_half.engage(x_m0, x_s0)
    slave_half.engage(x_m0, x_s0)
    if mbfc is not None:
        mbfc.reset(reading.v, reading.q)

    traces = {name: np.zeros(n_ticks) for name in TRACE_FIELDS}
    latest_master: PeerSignals | None = None
    latest_slave: PeerSignals | None = None
    energy = 0.0
    q_true_prev = plant.truth.q.copy()
    env_energy_prev = 0.0
    for k in range(n_ticks):
        t_ns = k * period_ns
        # -- slave node --
        reading = io.read()
        q, v = reading.q, reading.v
        pos, R, J, xd = slave_model.tool_state(q, v)
        F_e_world = R @ (reading.wrench_sensor[:3] - tare)
        x_s, xd_s, F_e_task = pos[axes], xd[axes], F_e_world[axes]
        received = m2s.receive(t_ns)
        if received is not None:
            latest_master = received
        F_cs = slave_half.step(x_s, xd_s, latest_master)
        J_task = J[axes]
        tau_d = J_task.T @ F_cs
        if mbfc is not None:
            tau = mbfc.step(q, v, tau_d, J_task.T @ F_e_task, period)
            tau_d_port = mbfc.last_tau_d_effective
        else:
            tau = tau_d
            tau_d_port = tau_d
        if not math.isfinite(float(tau.sum()) + float(tau_d_port.sum())):  # NaN or inf
            raise RunFailed(
                f"run {spec.describe()}: non-finite torque at t = {k * period:.4f} s: "
                f"command {tau.tolist()}, desired torque through the port "
                f"{tau_d_port.tolist()} (joint state q = {q.tolist()}, v = {v.tolist()}); "
                f"the controller diverged -- with MBFC check K_v dt < lambda_min(M) "
                f"(common.mbfc.check_gains) and the torque limits"
            )
        s2m.send(t_ns, PeerSignals(x_s, xd_s, F_e_task))
        # -- master node --
        x_m, xd_m = device.read()
        received = s2m.receive(t_ns)
        if received is not None:
            latest_slave = received
        F_cm = master_half.step(x_m, xd_m, latest_slave)
        m2s.send(t_ns, PeerSignals(x_m, xd_m, F_cm))
        # -- physics over the period --
        in_contact = plant.truth.in_contact
        device.step(F_cm, in_contact)
        io.step(tau)
        truth = plant.truth
        # E(t), eq. 5: tau_d is held over the period, so int tau_d^T q' dt = tau_d^T dq exactly.
        energy += float(tau_d_port @ (truth.q - q_true_prev)) - (
            truth.energy_environment - env_energy_prev
        )
        q_true_prev = truth.q.copy()
        env_energy_prev = truth.energy_environment
        e = (device.x - x_m0) - (truth.tool_position[axes] - x_s0_true[axes])
        traces["t"][k] = (k + 1) * period
        traces["F_e"][k] = -truth.F_e_world[0]
        traces["F_e_measured"][k] = -F_e_task[0]
        traces["F_h"][k] = -device.F_h[0]
        traces["neg_F_cm"][k] = F_cm[0]
        traces["x_s"][k] = truth.tool_position[0] - x_s0_true[0]
        traces["x_m"][k] = device.x[0] - x_m0[0]
        traces["e_norm"][k] = math.sqrt(float(e @ e))
        traces["slave_port_energy"][k] = energy
        traces["in_contact"][k] = 1.0 if truth.in_contact else 0.0

    for name, values in traces.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise RunFailed(f"run {spec.describe()}: {name} became {values[bad[0]]} at "
                            f"t = {traces['t'][bad[0]]:.4f} s; the simulation diverged")
    metrics = compute_metrics(config, traces)
    metrics = {
        "architecture": spec.architecture,
        "mbfc": spec.mbfc,
        "environment": spec.environment,
        **metrics,
        "messages_lost": m2s.lost + s2m.lost,
    }
    wall_x = plant.wall.x_wall - x_s0_true[0] if plant.wall.present else float("nan")
    return RunResult(spec, metrics, traces, wall_x, time.perf_counter() - started)


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    kernel = np.ones(n) / n
    return np.convolve(x, kernel, mode="same")


def compute_metrics(config: ExperimentConfig, tr: dict[str, np.ndarray]) -> dict:
    """The run metrics defined in the module docstring."""
    t = tr["t"]
    period = config.control.period
    T = config.duration
    contact = tr["in_contact"] > 0.5
    last1 = t > T - 1.0
    last25 = t > T - 2.5
    mean_fh = float(np.mean(tr["F_h"][last1]))
    mean_fe = float(np.mean(tr["F_e"][last1]))
    ratio = abs(mean_fe) / abs(mean_fh) if abs(mean_fh) > 1e-9 else float("nan")
    rms_mm = 1e3 * float(np.sqrt(np.mean(tr["e_norm"][last25] ** 2)))
    if contact.any():
        t_contact = float(t[np.argmax(contact)])
        window = t >= t_contact + 0.5
        if window.any():
            force = tr["F_e"][window]
            smooth = _moving_average(tr["F_e"], max(1, round(0.05 / period)))[window]
            fluct = float(np.sqrt(np.mean((force - smooth) ** 2)))
            kept = bool(np.all(contact[window]))
            stable = kept and fluct < 0.1 * abs(float(np.mean(force))) + 0.2
        else:
            fluct, stable = float("nan"), False
    else:
        t_contact, fluct, stable = float("nan"), float("nan"), False
    op = config.operator
    start = op.ramp_time + 0.2
    stop = (t_contact if contact.any() else T) - 0.05
    free = (t >= start) & (t <= stop)
    free_force = float(np.mean(tr["F_h"][free])) if free.any() else float("nan")
    return {
        "force_tracking_ratio": ratio,
        "rms_position_error_mm": rms_mm,
        "contact_stable": stable,
        "peak_contact_force_N": float(np.max(tr["F_e"])),
        "free_space_operator_force_N": free_force,
        "min_slave_port_energy_J": float(min(0.0, np.min(tr["slave_port_energy"]))),
        "contact_time_s": t_contact,
        "steady_contact_force_N": mean_fe,
        "steady_operator_force_N": mean_fh,
        "contact_force_fluctuation_N": fluct,
    }


def _run_job(args):
    config, spec, hal = args
    return run_one(config, spec, hal)


def run_matrix(config: ExperimentConfig, jobs: int = 1, hal: str = "sim") -> list[RunResult]:
    """Every run of the matrix; ``jobs > 1`` runs them in worker processes (same results).

    The gains are checked first (:func:`check_experiment_gains`). Whatever ends the matrix
    early -- a failed run, ``Interrupted``, ``KeyboardInterrupt`` -- terminates the workers
    before it propagates.

    Raises:
        ConfigError: MBFC's gain check refuses ``control.kv``.
        RunFailed: a run diverged.
    """
    check_experiment_gains(config)
    specs = matrix_specs(config)
    if jobs <= 1:
        return [run_one(config, s, hal) for s in specs]
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(specs)),
                               mp_context=multiprocessing.get_context("fork"),
                               initializer=worker_ignores_stop_signals)
    try:
        # The workers fork while the runs are submitted: the stop signals are blocked meanwhile,
        # so one arriving then is raised here, after the workers exist; they unblock them in
        # their initializer.
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            futures = [pool.submit(_run_job, (config, s, hal)) for s in specs]
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
        return [f.result() for f in futures]
    except BaseException:
        _terminate_workers(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _terminate_workers(pool: ProcessPoolExecutor) -> None:
    """SIGTERM to the pool's workers (Python 3.14 has ``terminate_workers`` for this)."""
    if hasattr(pool, "terminate_workers"):
        pool.terminate_workers()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        if process.is_alive():
            process.terminate()


def json_safe(value):
    """``value`` for JSON: NaN and inf become null, numpy scalars plain numbers, and dict keys
    starting with ``_`` (in-memory extras such as traces) are left out."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items() if not str(k).startswith("_")}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def summary(config: ExperimentConfig, results: list[RunResult]) -> dict:
    """The content of summary.json: deterministic for a given config (no wall-clock figures)."""
    return json_safe({
        "seed": config.seed,
        "duration_s": config.duration,
        "config": dataclasses.asdict(config),
        "runs": [r.metrics for r in results],
    })


def format_table(results: list[RunResult]) -> str:
    head = (f"{'architecture':<18} {'MBFC':<4} {'env':<9} {'F_e/F_h':>8} {'RMS e':>8} "
            f"{'stable':>6} {'peak F':>7} {'free F_h':>8} {'min E':>8} {'run':>6}")
    units = (f"{'':<18} {'':<4} {'':<9} {'':>8} {'mm':>8} {'':>6} {'N':>7} {'N':>8} "
             f"{'J':>8} {'s':>6}")
    lines = [head, units, "-" * len(head)]
    for r in results:
        mt = r.metrics
        lines.append(
            f"{mt['architecture']:<18} {'on' if mt['mbfc'] else 'off':<4} "
            f"{mt['environment']:<9} {mt['force_tracking_ratio']:>8.3f} "
            f"{mt['rms_position_error_mm']:>8.2f} {'yes' if mt['contact_stable'] else 'NO':>6} "
            f"{mt['peak_contact_force_N']:>7.2f} {mt['free_space_operator_force_N']:>8.3f} "
            f"{mt['min_slave_port_energy_J']:>8.4f} {r.elapsed_s:>6.2f}"
        )
    return "\n".join(lines)


def plot_architecture(results: list[RunResult], architecture: str, path: Path) -> None:
    """Fig. 14/16-style figure: F_e and -F_cm (top), x_s and x_m (bottom) for each run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in results if r.spec.architecture == architecture]
    if not runs:
        return
    fig, axes = plt.subplots(2, len(runs), figsize=(4.2 * len(runs), 6.0), sharex=True,
                             squeeze=False)
    for col, r in enumerate(runs):
        tr = r.traces
        ax = axes[0, col]
        ax.plot(tr["t"], tr["F_e"], label="$F_e$", lw=1.0)
        ax.plot(tr["t"], tr["neg_F_cm"], label="$-F_{cm}$", lw=1.0)
        ax.set_title(f"{r.spec.environment}, MBFC {'on' if r.spec.mbfc else 'off'}")
        ax.set_ylabel("force along $-x$ (N)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
        ax = axes[1, col]
        ax.plot(tr["t"], 1e3 * tr["x_s"], label="$x_s$", lw=1.0)
        ax.plot(tr["t"], 1e3 * tr["x_m"], label="$x_m$", lw=1.0)
        if math.isfinite(r.wall_x):
            ax.axhline(1e3 * r.wall_x, color="k", ls=":", lw=0.8, label="wall")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("x from start (mm)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(f"Impact experiments, {architecture} (lockstep simulation)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(config: ExperimentConfig, results: list[RunResult], out: Path) -> list[Path]:
    """summary.json and one PNG per architecture into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "summary.json"]
    paths[0].write_text(json.dumps(summary(config, results), indent=2, sort_keys=True) + "\n")
    for arch in dict.fromkeys(r.spec.architecture for r in results):
        png = out / f"impact_{arch}.png"
        plot_architecture(results, arch, png)
        paths.append(png)
    return paths
