"""MIT mini-cheetah CAN protocol (T-Motor AK-series / CubeMars actuators): codec and drive driver.

The protocol (Ben Katz's mini-cheetah motor controller firmware, adopted by T-Motor/CubeMars as
"MIT mode"; CubeMars *AK Series Actuator Driver Manual* V1.0.8, sec. 5.3):

Standard 11-bit frames at 1 Mbit/s. The host sends 8-byte frames on the motor's CAN id.

Special frames (8 bytes)::

    FF FF FF FF FF FF FF FC   enter motor mode (torque enabled)
    FF FF FF FF FF FF FF FD   exit motor mode (torque off)
    FF FF FF FF FF FF FF FE   set the present position as zero

Command (8 bytes, big-endian bit fields, 64 bits)::

    byte  0        1        2         3                4         5         6               7
          p[15:8]  p[7:0]   v[11:4]   v[3:0]|kp[11:8]  kp[7:0]   kd[11:4]  kd[3:0]|t[11:8]  t[7:0]

``p`` position (16 bit), ``v`` velocity, ``kp`` stiffness, ``kd`` damping, ``t`` feed-forward
torque (12 bit each). The motor applies ``t + kp (p - p_meas) + kd (v - v_meas)``.

Reply (6 bytes, or 8 on newer firmware), sent once for every frame the motor receives, on the
host id (``MitDriveConfig.master_id``, 0x000 by default) with the motor's id in byte 0::

    byte 0    byte 1    byte 2    byte 3    byte 4          byte 5    byte 6        byte 7
    id        p[15:8]   p[7:0]    v[11:4]   v[3:0]|t[11:8]  t[7:0]    temperature   error code

Every field is a linear map of a float over a per-model range ``[lo, hi]`` onto ``n`` bits::

    u = trunc((x - lo) * (2**n - 1) / (hi - lo))      (x clipped to [lo, hi] first)
    x = u * (hi - lo) / (2**n - 1) + lo

(the firmware's ``float_to_uint``/``uint_to_float``: truncation, so a decoded value is within
one step ``(hi - lo) / (2**n - 1)`` below the sent one; zero torque is sent as 0x7FF, i.e.
-0.0044 N m on an AK80-9). Positions are +-P_MAX, velocities +-V_MAX, torques +-T_MAX,
``kp`` 0..KP_MAX, ``kd`` 0..KD_MAX.

All quantities of the codec are at the actuator's output shaft (after its internal gearbox):
rad, rad/s, N m. :class:`MitDrive` converts to the joint through an extra external reduction
``gear_ratio``, a ``direction`` and a ``zero_offset``::

    q_joint   = zero_offset + direction * p_motor / gear_ratio          (rad)
    v_joint   = direction * v_motor / gear_ratio                        (rad/s)
    tau_joint = direction * gear_ratio * tau_motor                      (N m, lossless gear)

Details that are not in the sources, or differ between them, and what this module assumes (each
is defined once, below):

- The reply's position wraps around at +-P_MAX (the 16-bit field covers one span
  ``2 P_MAX``); :class:`MitDrive` unwraps it by assuming the motor moves less than ``P_MAX``
  between two replies (``_unwrap``).
- Byte 6 of an 8-byte reply is the temperature in whole degrees Celsius, unsigned, no offset
  (``decode_temperature``); byte 7 an error code with the meanings of :data:`ERROR_CODES`.
- Watchdog. The protocol has no heartbeat and no object to configure a communication timeout
  over CAN, so the HAL can neither set nor verify one: a killed or hung host leaves the motor
  applying its last command unless the motor's own firmware stops it. Firmwares that have a
  "CAN timeout" setting (ASSUMED for Ben Katz's firmware and its derivatives: a timeout set in
  the motor's serial set-up menu, 0 = off; check your motor) must have it set on the motor
  itself, to about the CiA 402 drives' heartbeat consumer time; the emulator models it
  (``MitMotorEmulator(can_timeout_s=...)``). Every orderly exit of the HAL still commands zero
  torque, then EXIT, and checks the reply.
- The motor answers every frame addressed to it, EXIT included (Katz firmware), so
  :meth:`MitDrive.configure` probes with EXIT, which is also the safe state to start from. A
  command received outside motor mode is answered but not applied, so a zero-torque command
  reads the state of a disabled motor.
"""

from __future__ import annotations

from common.can.errors import DeviceAbsentError, DeviceProtocolError
from common.can.mit import codec, driver, objects
from common.can.mit.codec import *  # noqa: F403 - the package re-exports its modules
from common.can.mit.driver import *  # noqa: F403 - the package re-exports its modules
from common.can.mit.objects import *  # noqa: F403 - the package re-exports its modules

# each module declares its names once, in its own __all__
__all__ = [
    *objects.__all__,
    *codec.__all__,
    *driver.__all__,
    "DeviceAbsentError",
    "DeviceProtocolError",
]
