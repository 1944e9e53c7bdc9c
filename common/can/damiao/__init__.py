"""Damiao DM-J series motors (DM-J4310-2EC, DM-J4340, DM-J6006, DM-J8006, DM-J8009, ...) in
MIT mode over classical CAN: the tables, codec, state and driver of one drive family.

Sources: Damiao's published motor manuals (达妙科技, github.com/dmBots, e.g. *DM-J6006-2EC
减速电机说明书 V1.0* and *DM-J8009P-2EC V1.1 减速电机说明书 V1.0*; the DM-J4310-2EC V1.1 manual
on gitee.com/kit-miao/DM-J4310-2EC), which define the MIT mode, the control and feedback
frames and the fault codes; the default ``PMAX``/``VMAX``/``TMAX`` of each model from the
Seeed Studio wiki's table of Damiao motors; OpenArm's "Motor CAN Communication" page
(enactic/openarm), which documents the same protocol for firmware versions ending in 15.

The protocol (standard 11-bit ids, 8 data bytes; one reply to every frame the motor gets):

- The host sends on the motor's ``CAN_ID`` (hardware file ``node_id``); the motor replies on
  its ``Master ID`` (``master_id``; Damiao: never 0, a distinct one per motor, e.g.
  ``CAN_ID + 0x10``).
- Special frames ``FF FF FF FF FF FF FF xx``: ``FC`` enable, ``FD`` disable, ``FE`` save the
  present position as zero, ``FB`` clear the error.
- MIT command, big-endian bit fields: ``p_des`` 16 bits, ``v_des`` 12, ``Kp`` 12, ``Kd`` 12,
  ``t_ff`` 12 (bytes ``p[15:8] p[7:0] v[11:4] v[3:0]|kp[11:8] kp[7:0] kd[11:4]
  kd[3:0]|t[11:8] t[7:0]``); the motor applies ``Kp (p_des - p) + Kd (v_des - v) + t_ff``.
- Feedback: ``D0 = ERR << 4 | (CAN_ID & 0x0F)``, ``D1..D2`` position (16 bits), ``D3..D5``
  velocity (12) and torque (12) as in the command, ``D6`` T_MOS and ``D7`` T_Rotor (deg C,
  unsigned). ``ERR``: 0 disabled, 1 enabled, 8 over-voltage, 9 under-voltage, A over-current,
  B MOS over-temperature, C rotor over-temperature, D communication lost (the motor's own CAN
  timeout), E overload (:class:`~.state.MotorState`).
- Every field maps a float over ``[-X_MAX, X_MAX]`` (``Kp`` 0..500, ``Kd`` 0..5) linearly
  onto its bits, truncating (:mod:`.codec`). ``PMAX``, ``VMAX``, ``TMAX`` are parameters of
  the motor, set with Damiao's tool; the hardware file's ``model`` names their factory
  defaults (:data:`.objects.MODEL_LIMITS`), which must match the motor.

What the driver assumes, beyond the sources:

- Torque-only use: ``p_des = v_des = Kp = Kd = 0``; the joint torque goes in ``t_ff``.
- The watchdog is the motor's own "CAN Timeout" parameter (units of 50 us, set with Damiao's
  tool): the driver cannot set it over CAN and does not verify it. Set it on every motor to
  about the CiA 402 drives' heartbeat consumer time; without it, a killed host leaves the
  motor applying its last command.
- A fault state (8..E) is a latched fault of the drive; clearing it (``FB``) is never done by
  the driver on its own (:meth:`~.driver.DamiaoDrive.clear_error` gives the frame).
"""

from __future__ import annotations

from common.can.damiao import codec, driver, objects, state
from common.can.damiao.codec import *  # noqa: F403 - the package re-exports its modules
from common.can.damiao.driver import *  # noqa: F403 - the package re-exports its modules
from common.can.damiao.objects import *  # noqa: F403 - the package re-exports its modules
from common.can.damiao.state import *  # noqa: F403 - the package re-exports its modules

# each module declares its names once, in its own __all__
__all__ = [
    *objects.__all__,
    *state.__all__,
    *codec.__all__,
    *driver.__all__,
]
