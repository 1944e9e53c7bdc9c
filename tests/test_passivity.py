"""The coupling's passivity observers and controllers (common.passivity) against closed forms:
an active port is made passive with the least damping that does it, the energies add up, and
two sides over a delayed, lossy channel keep the 2-port passive whatever the law does."""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
import pytest

from common.config import ConfigError, PassivityConfig
from common.passivity import CouplingPassivity

DT = 1e-3


def side(**overrides) -> CouplingPassivity:
    return CouplingPassivity(PassivityConfig(**overrides), DT, "slave")


def test_an_active_port_is_made_passive_with_the_least_damping():
    """A 'negative damper' law F = +b v gives out b |v|^2 each cycle. With no budget from the
    peer, the controller adds exactly the damping that leaves W at -threshold: after the
    first cycle that would cross it, alpha = (deficit) / (|v|^2 dt), W = -threshold to
    rounding, and any smaller alpha would have left W below it."""
    b, threshold = 30.0, 0.002
    pc = side(threshold_J=threshold, reserve_J=0.0, max_damping=1e4)
    pc.engage(0.0)
    v = np.array([0.2, -0.1])
    crossed = False
    for k in range(200):
        F = b * v
        W_before = pc.observed_J
        F_out = pc.control(k, F, v)
        alpha = float((F - F_out) @ v) / float(v @ v) if pc.active else 0.0
        pc.account(F_out, v)
        assert pc.observed_J >= -threshold - 1e-12
        if pc.active:
            deficit = -threshold - (W_before - float(F @ v) * DT)
            assert alpha == pytest.approx(deficit / (float(v @ v) * DT), rel=1e-12)
            assert pc.observed_J == pytest.approx(-threshold, abs=1e-12)
            smaller = W_before - float((F - 0.99 * alpha * v) @ v) * DT
            assert smaller < -threshold  # less damping would not have done it
            crossed = True
        else:
            assert np.array_equal(F_out, F)
    assert crossed
    # once at the threshold, all of the law's output is dissipated: alpha = b
    assert pc.max_damping_used == pytest.approx(b, rel=1e-9)


def test_without_control_the_observer_shows_the_port_active():
    pc = side(enabled=False, reserve_J=0.0)
    pc.engage(0.0)
    v = np.array([0.1])
    for k in range(100):
        F = pc.control(k, 20.0 * v, v)
        assert F[0] == pytest.approx(2.0)  # untouched
        pc.account(F, v)
    assert pc.observed_J == pytest.approx(-100 * 20.0 * 0.01 * DT)
    assert pc.cycles == 0 and pc.dissipated_J == 0.0


def test_the_energies_add_up():
    """Per side: the port sums are the integral of the power; the tank plus what was passed on
    plus what was withheld is what came in less what went out plus what the peer passed, less
    what was dropped; what was passed is ``pass_fraction`` of what came in and was not kept;
    the dissipated energy is the sum of alpha |v|^2 dt."""
    rng = np.random.default_rng(7)
    pc = side(reserve_J=0.01, tank_max_J=0.05, max_damping=50.0, pass_fraction=0.7)
    pc.engage(0.0)
    peer = 0.0
    into = out = dissipated = 0.0
    for k in range(3000):
        if k % 7 == 0:
            peer += abs(rng.normal(0.0, 0.004))
            pc.observe(peer)
        v = rng.normal(0.0, 0.1, 2)
        F = rng.normal(0.0, 3.0, 2)
        F_out = pc.control(k, F, v)
        dissipated += float((F - F_out) @ v) * DT
        pc.account(F_out, v)
        p = -float(F_out @ v)
        into += max(p, 0.0) * DT
        out += max(-p, 0.0) * DT
    assert pc.port.into == pytest.approx(into, rel=1e-12)
    assert pc.port.out == pytest.approx(out, rel=1e-12)
    assert pc.tank_J + pc.passed_J + pc.withheld_J == pytest.approx(
        into - out + peer - pc.dropped_J, abs=1e-12)
    assert pc.passed_J == pytest.approx(0.7 / 0.3 * pc.withheld_J, rel=1e-9)
    assert pc.dissipated_J == pytest.approx(dissipated, rel=1e-9)
    assert pc.dropped_J > 0.0  # the cap was reached in this run, and kept
    assert pc.tank_J <= 0.05 + 1e-12


@pytest.mark.parametrize("delay, loss, reserve", [(0, 0.0, 0.0), (5, 0.01, 0.02),
                                                   (200, 0.05, 0.02), (37, 0.3, 0.1)])
def test_two_sides_over_a_delayed_lossy_channel_keep_the_two_port_passive(delay, loss, reserve):
    """Both sides run an arbitrary (random, active) law; each side's passed sum reaches the other
    ``delay`` cycles later unless lost. Whatever happens, the 2-port's net energy,
    E_in,m + E_in,s - E_out,m - E_out,s, stays above -2 threshold (the sum of the two sides'
    allowances) at every cycle. Without the controllers it does not."""
    threshold = 0.002
    for enabled in (True, False):
        rng = np.random.default_rng(delay * 1000 + int(loss * 100))
        cfg = dict(enabled=enabled, threshold_J=threshold, reserve_J=reserve,
                   max_damping=1e6)
        m = CouplingPassivity(PassivityConfig(**cfg), DT, "master")
        s = CouplingPassivity(PassivityConfig(**cfg), DT, "slave")
        m.engage(0.0)
        s.engage(0.0)
        to_s: deque = deque()
        to_m: deque = deque()
        worst = 0.0
        for k in range(4000):
            for me, inbox in ((m, to_m), (s, to_s)):
                while inbox and inbox[0][0] <= k:
                    me.observe(inbox.popleft()[1])
            for me, outbox in ((m, to_s), (s, to_m)):
                v = rng.normal(0.0, 0.05, 2)
                F = rng.normal(0.0, 2.0, 2) + 5.0 * v  # an active law on average
                F_out = me.control(k, F, v)
                me.account(F_out, v)
                if rng.random() >= loss:
                    outbox.append((k + delay, me.passed_J))
            net = m.port.into + s.port.into - m.port.out - s.port.out
            worst = min(worst, net)
        if enabled:
            assert worst >= -2 * threshold - 1e-9, worst
        else:
            assert worst < -0.1  # the law alone is active (about -0.2 J)


def test_a_capped_controller_reports_what_it_could_not_dissipate():
    pc = side(reserve_J=0.0, max_damping=5.0, threshold_J=0.0)
    pc.engage(0.0)
    v = np.array([0.3])
    for k in range(500):
        pc.account(pc.control(k, 40.0 * v, v), v)
    assert pc.max_damping_used == 5.0
    assert pc.observed_J == pytest.approx(-500 * (40.0 - 5.0) * 0.09 * DT, rel=1e-9)
    assert pc.min_observed_J == pytest.approx(pc.observed_J)
    status = pc.status()
    assert status["active"] and status["events"] == 1 and status["cycles"] == 500
    assert status["activations_t_ns"] == [0]


def test_energy_that_came_in_is_kept_up_to_the_reserve_then_passed_on():
    pc = side(reserve_J=0.01, pass_fraction=1.0)
    pc.engage(0.0)
    v = np.array([0.1])
    for _ in range(1000):  # the peer pushes against the coupling: 0.5 W into the 2-port
        pc.account(np.array([-5.0]), v)
    assert pc.tank_J == pytest.approx(0.01)
    assert pc.passed_J == pytest.approx(0.5 - 0.01)
    # ... and the kept energy may go out again at this port (reflection), undamped
    F = np.array([5.0])
    for k in range(18):  # 18 cycles of 0.5 mJ: 9 mJ of the 10 kept
        assert np.array_equal(pc.control(k, F, v), F)
        pc.account(F, v)
    assert not pc.active


def test_the_peer_budget_is_monotone_finite_and_per_engagement():
    pc = side(reserve_J=0.0, tank_max_J=10.0)
    pc.engage(5.0)  # what the peer passed before this engagement is not ours
    assert pc.observed_J == 0.0
    pc.observe(5.5)
    assert pc.observed_J == pytest.approx(0.5)
    for bad in (5.2, math.nan, -math.inf, math.inf):
        pc.observe(bad)
    assert pc.observed_J == pytest.approx(0.5)
    pc.disengage()
    pc.observe(9.0)  # not engaged: nothing credited
    pc.engage(9.0)
    assert pc.observed_J == 0.0
    pc.observe(1e9)
    assert pc.observed_J == 10.0 and pc.dropped_J == pytest.approx(1e9 - 9.0 - 10.0)


def test_a_round_trip_loses_all_but_pass_fraction_squared():
    """Energy put in at the master, let out at the slave, put back in there and let out at the
    master again: with pass_fraction g each side passes g of what came in, so the master may
    let out at most g^2 of what it put in (closed form), and the controller holds it there."""
    g = 0.8
    cfg = PassivityConfig(pass_fraction=g, threshold_J=0.0, tank_max_J=1.0)  # no cap at 0.1 J
    m = CouplingPassivity(cfg, DT, "master")
    s = CouplingPassivity(cfg, DT, "slave")
    m.engage(0.0)
    s.engage(0.0)
    v = np.array([0.1])
    for _ in range(100):  # 1 W into the master port for 0.1 s: 0.1 J in
        m.account(np.array([-10.0]), v)
    s.observe(m.passed_J)
    assert s.observed_J == pytest.approx(g * 0.1)
    for k in range(200):  # the slave lets out all it may, then takes it back in
        s.account(s.control(k, np.array([10.0]), v), v)
    assert s.observed_J == pytest.approx(0.0, abs=1e-12)
    for _ in range(round(g * 100)):
        s.account(np.array([-10.0]), v)  # what it let out comes back in: g 0.1 J
    m.observe(s.passed_J)
    assert m.observed_J == pytest.approx(g * g * 0.1)
    let_out = 0.0
    for k in range(400):
        F = m.control(k, np.array([10.0]), v)
        let_out += float(F @ v) * DT
        m.account(F, v)
    assert let_out == pytest.approx(g * g * 0.1, rel=1e-9)


@pytest.mark.parametrize("values, key", [({"threshold_J": -1.0}, "threshold_J"),
                                         ({"max_damping": math.nan}, "max_damping"),
                                         ({"reserve_J": -0.1}, "reserve_J"),
                                         ({"reserve_J": 0.01, "tank_max_J": 0.001}, "tank_max_J"),
                                         ({"pass_fraction": 1.5}, "pass_fraction"),
                                         ({"force_filter_s": -0.01}, "force_filter_s"),
                                         ({"force_filter_s": math.inf}, "force_filter_s")])
def test_bad_passivity_config_is_refused_with_the_key_named(values, key):
    with pytest.raises(ConfigError, match=key):
        PassivityConfig(**values).validate()


def test_the_force_channel_fades_by_what_went_past_the_threshold_and_recovers():
    """Closed form of the fade: a port that lets out ``P`` W from an empty tank crosses
    ``-threshold`` after ``threshold / (P dt)`` cycles; from then on each cycle's gain falls by
    ``(P dt - floor dt) / fade_energy_J`` and climbs by ``dt / fade_recovery_s`` (never above 1);
    once nothing
    goes out, it climbs back linearly to 1. The tank's books are those without the fade."""
    threshold, fade, floor, recovery = 1e-4, 1e-3, 0.04, 1.0
    pc = side(threshold_J=threshold, fade_energy_J=fade, fade_floor_W=floor,
              fade_recovery_s=recovery)
    twin = side(threshold_J=threshold, fade_energy_J=0.0)  # the same books, no fade
    assert pc.fades and not twin.fades
    pc.engage(0.0)
    twin.engage(0.0)
    power = 0.1  # W let out: 100 uJ a cycle
    for _ in range(1):  # the first cycle reaches exactly -threshold: nothing past it
        pc.account_power(-power)
        twin.account_power(-power)
    assert pc.observed_J == pytest.approx(-threshold)
    assert pc.channel_gain == 1.0 and pc.fade_cycles == 0
    down, up = (power - floor) * DT / fade, DT / recovery  # per cycle (at 1, it climbs no more)
    for k in range(1, 11):
        pc.account_power(-power)
        twin.account_power(-power)
        assert pc.channel_gain == pytest.approx(1.0 - k * down + (k - 1) * up, rel=1e-9)
    assert pc.faded_J == pytest.approx(10 * (power - floor) * DT, rel=1e-9)
    assert pc.fade_cycles == 10
    assert pc.tank_J == twin.tank_J and pc.port.out == twin.port.out  # books untouched
    low = pc.channel_gain
    for k in range(1, 101):  # quiet: climbs back at 1 / recovery per second
        pc.account_power(0.0)
        assert pc.channel_gain == pytest.approx(min(1.0, low + k * DT / recovery), rel=1e-9)
    assert pc.min_gain == pytest.approx(low)
    status = pc.status()["fade"]
    assert status["on"] and status["cycles"] == 10 and status["min_gain"] == pytest.approx(low)
    # a small outflow, under the floor, does not fade it
    g = pc.channel_gain
    pc.account_power(-0.5 * floor)
    assert pc.channel_gain == pytest.approx(min(1.0, g + DT / recovery))


def test_the_fade_scales_the_force_channel_only_and_is_off_where_configured():
    position, force = np.array([1.0, -2.0]), np.array([0.5, 0.25])
    pc = side(threshold_J=0.0, fade_energy_J=1e-3, fade_floor_W=0.0)
    pc.engage(0.0)
    assert np.array_equal(pc.law_force(position, force), position + force)
    pc.account_power(-0.5)  # 0.5 mJ past the threshold: g = 0.5
    g = pc.channel_gain
    assert g == pytest.approx(0.5)
    assert np.array_equal(pc.law_force(position, force), position + g * force)
    pc.disengage()
    assert pc.channel_gain == 1.0
    pc.engage(0.0)  # a new engagement starts at full gain
    assert pc.channel_gain == 1.0
    # the master fades only with fade_master; neither side with the controllers off
    cfg = PassivityConfig()
    assert not CouplingPassivity(cfg, DT, "master").fades
    assert CouplingPassivity(cfg, DT, "slave").fades
    assert CouplingPassivity(PassivityConfig(fade_master=True), DT, "master").fades
    assert not CouplingPassivity(PassivityConfig(enabled=False), DT, "slave").fades
    assert not CouplingPassivity(PassivityConfig(fade_energy_J=0.0), DT, "slave").fades


def test_the_force_channel_is_low_passed_in_closed_form_and_the_position_channel_is_not():
    """A step of the force channel after engagement comes through as a first-order response,
    ``y_k = F0 + (F1 - F0)(1 - a^k)`` with ``a = tau / (tau + dt)``; the first value after
    engaging passes as it is, the PD channel is never filtered, and a steady force channel
    is passed unchanged (unit DC gain). Only the slave filters by default; no side with the
    controllers off or ``force_filter_s = 0``."""
    tau = 0.01
    pc = side(force_filter_s=tau, fade_energy_J=0.0)
    assert pc.filters
    position = np.array([0.3, -0.2])
    F0, F1 = np.array([1.0, 2.0]), np.array([5.0, -2.0])
    pc.engage(0.0)
    assert np.array_equal(pc.law_force(position, F0), position + F0)
    a = tau / (tau + DT)
    for k in range(1, 60):
        expected = position + F0 + (F1 - F0) * (1.0 - a ** k)
        assert np.allclose(pc.law_force(position, F1), expected, rtol=0, atol=1e-12), k
    for _ in range(2000):
        out = pc.law_force(position, F1)
    assert np.allclose(out, position + F1, rtol=0, atol=1e-9)
    # a new engagement starts the filter afresh from the force channel it is given
    pc.disengage()
    pc.engage(0.0)
    assert np.array_equal(pc.law_force(position, F0), position + F0)
    assert pc.status()["fade"]["filter_s"] == tau
    cfg = PassivityConfig()
    assert cfg.force_filter_s > 0.0
    assert CouplingPassivity(cfg, DT, "slave").filters
    assert not CouplingPassivity(cfg, DT, "master").filters
    assert CouplingPassivity(PassivityConfig(fade_master=True), DT, "master").filters
    assert not CouplingPassivity(PassivityConfig(enabled=False), DT, "slave").filters
    off = CouplingPassivity(PassivityConfig(force_filter_s=0.0), DT, "slave")
    assert not off.filters
    off.engage(0.0)
    off.law_force(position, F0)
    assert np.array_equal(off.law_force(position, F1), position + F1)


@pytest.mark.parametrize("delay, loss", [(20, 0.01), (200, 0.1)])
def test_the_two_port_identity_holds_to_rounding_with_the_fade(delay, loss):
    """Both sides fade and low-pass their force channel (random, active laws) over a channel
    with delay, random extra delay (reordering) and loss: at every cycle the 2-port's net energy
    is the sum of the tanks, the energy in flight, withheld and dropped, to machine precision."""
    rng = np.random.default_rng(delay)
    cfg = PassivityConfig(fade_master=True, max_damping=50.0)
    m = CouplingPassivity(cfg, DT, "master")
    s = CouplingPassivity(cfg, DT, "slave")
    assert m.filters and s.filters
    m.engage(0.0)
    s.engage(0.0)
    boxes = {id(m): [], id(s): []}  # (arrival cycle, passed sum) for that side
    faded = False
    for k in range(3000):
        for me in (m, s):
            inbox = boxes[id(me)]
            for item in [i for i in inbox if i[0] <= k]:
                me.observe(item[1])
                inbox.remove(item)
        for me, peer in ((m, s), (s, m)):
            v = rng.normal(0.0, 0.05, 2)
            F = me.law_force(rng.normal(0.0, 1.0, 2) + 2.0 * v, rng.normal(0.0, 2.0, 2))
            me.account(me.control(k, F, v), v)
            if rng.random() >= loss:
                boxes[id(peer)].append((k + delay + int(rng.integers(0, 30)), me.passed_J))
        faded |= min(m.channel_gain, s.channel_gain) < 1.0
        net = m.port.into + s.port.into - m.port.out - s.port.out
        in_flight = (m.passed_J - s._peer_passed) + (s.passed_J - m._peer_passed)
        books = (m.tank_J + s.tank_J + in_flight + m.withheld_J + s.withheld_J
                 + m.dropped_J + s.dropped_J)
        assert net == pytest.approx(books, abs=1e-12), k
    assert faded


@pytest.mark.slow
def test_four_channel_mbfc_settles_on_aluminum_at_200_ms_with_the_filter_and_bounces_without():
    """The delay matrix's hardest case at its longest delay: four-channel + MBFC on aluminum at
    200 ms one-way with 1 % loss, the shipped controllers on. It stays on the wall, its peak is
    within twice position-position's, the coupling's energy stays above the stated bound and
    the force tracking within 2 %. Without the force channel's low-pass
    (``force_filter_s = 0``, the fade alone) the impact's first echo comes back at full gain
    and keeps it bouncing; at 50 ms, with neither the filter nor the fade, it bounces too."""
    from sim.config import load_config
    from sim.delay_matrix import config_at
    from sim.experiments import RunSpec, run_one

    spec = RunSpec("four-channel", True, "aluminum")
    point = config_at(load_config(), 200.0, 0.0, 0.01)
    m = run_one(point, spec).metrics
    pp = run_one(point, RunSpec("position-position", True, "aluminum")).metrics
    assert m["contact_stable"], m
    assert m["peak_contact_force_N"] <= 2.0 * pp["peak_contact_force_N"]
    assert m["min_coupling_energy_J"] >= -0.06
    assert m["force_tracking_ratio"] == pytest.approx(1.0, abs=0.02)
    assert m["disengaged_cycles"] == 0
    unfiltered = dataclasses.replace(point.passivity, force_filter_s=0.0)
    assert not run_one(dataclasses.replace(point, passivity=unfiltered),
                       spec).metrics["contact_stable"]
    at50 = config_at(load_config(), 50.0, 0.0, 0.01)
    bare = dataclasses.replace(at50.passivity, force_filter_s=0.0, fade_energy_J=0.0)
    assert not run_one(dataclasses.replace(at50, passivity=bare), spec).metrics["contact_stable"]
