"""Teleoperation laws, each split into a master half and a slave half.

Both laws work in Cartesian task space (the ``m`` task axes, e.g. world x and y for the planar
arm); each side maps its control force to joints through its own ``J^T``. The halves exchange only
measured signals: positions, velocities and forces (:class:`PeerSignals`), so they run unchanged
in one lockstep process or in two processes with a network between them.

Sign conventions (docs/architecture.md, eq. 88): ``F_cm`` is the control force on the master device,
``F_cs`` the control force on the slave (the desired force ``F_d`` of the slave 2-port, and the
input of MBFC), ``F_e`` the force the slave applies on the environment, ``F_h`` the force of the
operator on the master. The coupling error is measured from origins fixed at engagement::

    e = (x_m - x_m0) - (x_s - x_s0),   e' = x_m' - x_s'
    F_pd = K_p e + K_d e'

Position-position (eq. 88)::

    F_cs = F_pd,     F_cm = -F_pd

Modified 4-channel (section 5.2, Fig. 15). Lawrence's 4-channel controller has four channels:
position (C1, C4), force (C2, C3), plus inverse dynamics. We drop the inverse dynamics (they need
accelerations and exact models) and, the master having no force sensor, use ``F_h ~= -F_cm``
(the master is light and back-drivable, section 5.1.1)::

    F_cm = -F_pd - C_2 F_e                    (master: PD channel + environment force fed back)
    F_cs =  F_pd + C_3 F_h_hat,  F_h_hat = -F_cm   (slave: PD channel + operator force fed forward)

with ``C_2 = C_3 = 1``. At rest, with a light master (``F_h = -F_cm``) and a frictionless slave
(``F_cs = F_e``), these give ``F_h = F_pd + F_e`` and ``F_pd + F_h = F_e``, hence ``F_pd = 0`` and
``F_h = F_e``: force tracking and zero position error at steady state, as the paper expects. The
force channels form a loop through both halves and the network, which is what costs absolute
stability against stiff environments (section 5.2.1).

Each side's PD channel uses its own current measurement and the newest peer signals received, so
``F_cs`` and ``-F_cm`` differ while signals are in flight. ``split`` gives each half's force in
its two channels (PD and force), so the coupling's passivity control (``common.passivity``) can
fade the force channel alone.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "CouplingGains",
    "PeerSignals",
    "MasterHalf",
    "SlaveHalf",
    "LAWS",
    "make_law",
]


@dataclass(frozen=True)
class CouplingGains:
    """Gains of a teleoperation law (defaults: the paper's, section 5.1)."""

    kp: float = 200.0  # position coupling stiffness K_p (N/m)
    kd: float = 6.0  # position coupling damping K_d (N s/m)
    force_feedback: float = 1.0  # C_2: F_e fed back to the master (4-channel only)
    force_feedforward: float = 1.0  # C_3: estimated F_h fed forward to the slave (4-channel only)

    def __post_init__(self):
        for name in ("kp", "kd", "force_feedback", "force_feedforward"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"coupling gain {name} must be finite and >= 0, got {value}")


@dataclass(frozen=True)
class PeerSignals:
    """What one half receives from the other: measured task-space signals.

    From the slave: its tool position ``x`` (m), velocity ``xdot`` (m/s) and the measured
    environment force ``force`` = F_e (N). From the master: ``x``, ``xdot`` and its control force
    ``force`` = F_cm (N). All in the shared task frame (world axes of the task).
    """

    x: np.ndarray
    xdot: np.ndarray
    force: np.ndarray


@functools.lru_cache(maxsize=8)
def _zero_channel(n: int) -> np.ndarray:
    """The force channel of position-position, n zeros: built once, read-only."""
    zero = np.zeros(n)
    zero.flags.writeable = False
    return zero


@dataclass
class _Half:
    gains: CouplingGains = field(default_factory=CouplingGains)
    four_channel: bool = False
    # Origins of the coupling, fixed at engagement (task frame, m).
    master_origin: np.ndarray | None = None
    slave_origin: np.ndarray | None = None

    def engage(self, master_origin: np.ndarray, slave_origin: np.ndarray) -> None:
        """Fix the coupling origins: from now on ``e = (x_m - x_m0) - (x_s - x_s0)``.

        Engaging with both sides' current poses makes ``e = 0``: no jump on either side.
        """
        self.master_origin = np.array(master_origin, dtype=float)
        self.slave_origin = np.array(slave_origin, dtype=float)

    @property
    def engaged(self) -> bool:
        return self.master_origin is not None

    def _pd(self, x_m, xd_m, x_s, xd_s) -> np.ndarray:
        e = (x_m - self.master_origin) - (x_s - self.slave_origin)
        return self.gains.kp * e + self.gains.kd * (xd_m - xd_s)


class MasterHalf(_Half):
    """The master's half of a law: computes ``F_cm`` from its own state and the slave's signals."""

    def step(self, x_m: np.ndarray, xd_m: np.ndarray, slave: PeerSignals | None) -> np.ndarray:
        """Control force on the master device, ``F_cm`` (N). Zero until engaged and heard from."""
        position, force = self.split(x_m, xd_m, slave)
        return position + force

    def split(self, x_m: np.ndarray, xd_m: np.ndarray, slave: PeerSignals | None
              ) -> tuple[np.ndarray, np.ndarray]:
        """``F_cm`` in its two channels: the PD channel ``-F_pd`` and the force channel
        ``-C_2 F_e`` (zero for position-position); their sum is :meth:`step`'s."""
        if slave is None or not self.engaged:
            zero = np.zeros_like(x_m, dtype=float)
            return zero, zero
        position = -self._pd(x_m, xd_m, slave.x, slave.xdot)
        if not self.four_channel:
            return position, _zero_channel(position.size)
        return position, -(self.gains.force_feedback * np.asarray(slave.force, dtype=float))


class SlaveHalf(_Half):
    """The slave's half of a law: computes ``F_cs`` (= F_d of the slave 2-port)."""

    def step(self, x_s: np.ndarray, xd_s: np.ndarray, master: PeerSignals | None) -> np.ndarray:
        """Control force on the slave, ``F_cs`` (N). Zero until engaged and heard from."""
        position, force = self.split(x_s, xd_s, master)
        return position + force

    def split(self, x_s: np.ndarray, xd_s: np.ndarray, master: PeerSignals | None
              ) -> tuple[np.ndarray, np.ndarray]:
        """``F_cs`` in its two channels: the PD channel ``F_pd`` and the force channel
        ``C_3 F_h_hat`` (zero for position-position); their sum is :meth:`step`'s."""
        if master is None or not self.engaged:
            zero = np.zeros_like(x_s, dtype=float)
            return zero, zero
        position = self._pd(master.x, master.xdot, x_s, xd_s)
        if not self.four_channel:
            return position, _zero_channel(position.size)
        F_h_hat = -np.asarray(master.force, dtype=float)
        return position, self.gains.force_feedforward * F_h_hat


#: Laws by name: whether each uses the 4-channel force channels.
LAWS = {"position-position": False, "four-channel": True}


def make_law(name: str, gains: CouplingGains | None = None) -> tuple[MasterHalf, SlaveHalf]:
    """Both halves of the law ``name`` ("position-position" or "four-channel").

    Raises:
        ValueError: unknown law name.
    """
    if name not in LAWS:
        raise ValueError(f"unknown teleoperation law {name!r}; choose one of {sorted(LAWS)}")
    gains = gains or CouplingGains()
    return (
        MasterHalf(gains=gains, four_channel=LAWS[name]),
        SlaveHalf(gains=gains, four_channel=LAWS[name]),
    )
