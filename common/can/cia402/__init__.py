"""CiA 402 (CANopen drive profile) torque drives: the wire codec and a loop-driven driver.

A joint of the slave robot is driven by a CANopen servo drive in *cyclic synchronous torque*
mode (CST, modes of operation 0x6060 = 10). The HAL owns the timing: once per 1 ms cycle it
takes the RPDO frame(s) of every drive (:meth:`Cia402Drive.command_frames`), sends them and a
SYNC, then reads replies until its per-cycle deadline and hands each frame to
:meth:`Cia402Drive.on_frame`. No library thread sends anything during the cycle.

Wire format (CiA 301 / CiA 402, node id ``n``, all fields little-endian)::

    NMT      0x000      [command, node]        0x01 start, 0x02 stop, 0x80 pre-operational,
                                               0x81 reset node, 0x82 reset communication
    SYNC     0x080      []                     (or [counter])
    EMCY     0x080+n    [code lo, code hi, error register 0x1001, 5 vendor bytes]
    TPDO1    0x180+n    statusword 0x6041 (u16) | position actual 0x6064 (i32, counts)  6 bytes
    TPDO2    0x280+n    velocity actual 0x606C (i32) | torque actual 0x6077 (i16, per mille)  6
    TPDO3    0x380+n    digital inputs 0x60FD (u32)  4 bytes; only on a drive that reads a
                        leader arm's dead-man switch (``DriveConfig.digital_inputs``)
    RPDO1    0x200+n    controlword 0x6040 (u16) | target torque 0x6071 (i16, per mille)  4 bytes
    SDO      0x600+n (request), 0x580+n (response), 8 bytes, expedited transfers
    NMT error control (boot-up, heartbeat)  0x700+n  [state]; the HAL's own heartbeat on
                                            0x700 + its node id (see "Watchdog" below)

Statusword, position and velocity (10 bytes) do not fit one classic CAN frame, so velocity and
measured torque ride in TPDO2. All PDOs are synchronous (transmission type 1): an RPDO received
before a SYNC is applied at that SYNC, and the TPDOs carry what the drive sampled at the SYNC.

Units. Target and actual torque are in per mille of the motor rated torque 0x6076 (mN m).
Position is in encoder counts per motor revolution. Velocity actual 0x606C is in the unit the
hardware file's ``velocity_unit`` names (``DriveConfig.velocity_unit``), of the motor shaft:

- ``"counts/s"`` (default): encoder counts per second (``velocity_units_per_rps`` may give
  another count per motor rev/s); 0x60A9 is not read;
- ``"rpm"``: motor revolutions per minute; where the drive has 0x60A9 "SI unit velocity",
  ``configure`` reads it and refuses a drive that names another unit;
- ``"si"``: the unit 0x60A9 names, read at ``configure`` (a drive without it is refused).

0x60A9 (UNSIGNED32, CiA 402 / ETG.6010, unit encoding of ETG.1004) is four bytes, from the
most significant: a prefix (a signed power of ten: 0x00 = 1, 0xFD = 10^-3), the numerator
unit, the denominator unit, a reserved 0. The units this driver decodes
(:func:`decode_si_unit_velocity`) are revolution 0xB4 and radian 0x10 over second 0x03 and
minute 0x47: the CiA default 0x00B44700 is 1 rpm, 0xFDB44700 is 0.001 rpm, 0x00100300 is
1 rad/s. Any other code is refused, never guessed. (The factor group, 0x6091 gear ratio and
0x6092 feed constant, is assumed to be the identity: 0x6064 and 0x606C are of the motor.)
``velocity_units_per_rps`` below is the resulting number of 0x606C units per motor rev/s.
At the joint::

    q_joint   = zero_offset + direction * 2 pi * counts / encoder_counts / gear_ratio     (rad)
    v_joint   = direction * 2 pi * units / velocity_units_per_rps / gear_ratio           (rad/s)
    tau_motor = direction * tau_joint / gear_ratio                                        (N m)
    permille  = round(1000 * tau_motor / rated_torque)

Power state machine (CiA 402 fig. "state machine", statusword bits 6,5,3,2,1,0)::

    NOT_READY_TO_SWITCH_ON -> SWITCH_ON_DISABLED -shutdown 0x06-> READY_TO_SWITCH_ON
      -switch on 0x07-> SWITCHED_ON -enable operation 0x0F-> OPERATION_ENABLED
    any -fault-> FAULT_REACTION_ACTIVE -> FAULT -fault reset 0x80 (rising edge)-> SWITCH_ON_DISABLED

The driver walks this machine one step per cycle from what the last TPDO1 reported, never
re-enables on its own after the drive left OPERATION_ENABLED, and commands zero torque unless
the drive reports OPERATION_ENABLED, enabling was asked for and no fault is latched.

Samples are tied to the SYNC they answer (:meth:`Cia402Drive.sync_sent`): a TPDO is this
cycle's sample only if it arrived after this cycle's SYNC, and when the previous SYNC got no
TPDO at all by the time of this one, the first TPDO after it is taken as the previous SYNC's
late answer, not as this cycle's sample. (A TPDO carries no SYNC counter; if that first frame
was in fact this SYNC's and the previous one's was lost, the cost is one more missed cycle.)

Watchdog (CiA 301 heartbeat, CiA 402 0x6007). ``configure`` writes the consumer heartbeat time
0x1016:01 = (HAL node id << 16) | time in ms, and the abort connection option code 0x6007. The
HAL produces the heartbeat from its control cycle; the drive starts watching at the first one
it receives, and if none comes for the consumer time it signals EMCY 0x8130 and takes the
0x6007 action. The default 2, "disable voltage", switches the power stage off at once
(transitions 9/12 to SWITCH_ON_DISABLED, the drive's brake logic engages): the same state the
HAL's own shutdown leaves, reached without the ramps of quick stop (3: the drive keeps
producing torque while it decelerates, and in CST it ramps the very torque the dead controller
asked for) or of the fault reaction 0x605E that 1, "fault signal", goes through, and with no
latched FAULT to reset after a normal exit (a normal exit also stops the heartbeat).

Torque off, confirmed (:meth:`Cia402Drive.confirm_off`, the HAL's every exit path): the RPDO
with controlword "disable voltage" and target torque 0 is sent and a SYNC applies it (the HAL
does both); then by SDO target torque 0x6071 = 0 and controlword 0x6040 = 0x0000, and the
statusword 0x6041 read back must show the drive out of OPERATION_ENABLED (and quick stop); then
NMT enter pre-operational (:meth:`Cia402Drive.pre_operational_frame`), so no RPDO applies.

Configuration (:meth:`Cia402Drive.configure`) uses canopen's NMT master, SDO client and PDO
maps over a :class:`canopen.Network` wrapping the injected bus. Blocking SDO transfers need the
replies fed back while the caller waits, so ``configure`` runs a short-lived
:class:`can.Notifier` on the bus that hands every frame to :meth:`Cia402Drive.on_frame`, and
stops it before returning (if another notifier already owns the bus, its owner must route the
frames to ``on_frame``). No SYNC producer or periodic PDO task is ever started.
"""

from __future__ import annotations

from common.can.cia402 import codec, driver, objects, state
from common.can.cia402.codec import *  # noqa: F403 - the package re-exports its modules
from common.can.cia402.driver import *  # noqa: F403 - the package re-exports its modules
from common.can.cia402.objects import *  # noqa: F403 - the package re-exports its modules
from common.can.cia402.state import *  # noqa: F403 - the package re-exports its modules
from common.can.errors import DeviceAbsentError, DriveConfigurationError, DriveStateError

# each module declares its names once, in its own __all__
__all__ = [
    *objects.__all__,
    *state.__all__,
    *codec.__all__,
    *driver.__all__,
    "DeviceAbsentError",
    "DriveConfigurationError",
    "DriveStateError",
]
