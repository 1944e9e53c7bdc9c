"""The simulated operator's dead-man switch and patience (``sim.hal.SimMasterHal``)."""

from __future__ import annotations

import numpy as np

from common.config import NodeConfig
from sim.hal import SimMasterHal


def run(hal: SimMasterHal, cycles: int, present: bool, coupled: bool) -> list[bool]:
    held = []
    for _ in range(cycles):
        hal.observe_remote(None, present=present, coupled=coupled)
        held.append(hal.read(0).deadman)
        hal.write(0, np.zeros(hal.n))
    return held


def started(scenario: dict | None = None) -> SimMasterHal:
    hal = SimMasterHal(NodeConfig(), scenario)
    hal.configure()
    hal.activate()
    return hal


def test_pressed_only_after_seeing_the_slave_then_held_while_coupled() -> None:
    hal = started()
    assert not any(run(hal, 500, present=False, coupled=False))  # no slave: hands off
    held = run(hal, 400, present=True, coupled=False)
    first = held.index(True)
    assert 195 <= first <= 205  # deadman_press_delay = 0.2 s after seeing it
    assert all(run(hal, 3000, present=True, coupled=True))  # coupled: held throughout


def test_released_and_pressed_again_when_the_coupling_does_not_come() -> None:
    hal = started()
    held = run(hal, 3000, present=True, coupled=False)
    edges = np.flatnonzero(np.diff(np.array(held, dtype=int)))
    # press at 0.2 s, release 1.0 s later for 0.1 s, press again, ...
    np.testing.assert_allclose(edges[:4] + 1, [200, 1200, 1300, 2300], atol=2)


def test_scripted_releases() -> None:
    hal = started({"operator": {"deadman_releases": [1.0, 1.5], "release_time": 0.05}})
    held = run(hal, 2000, present=True, coupled=True)
    released = np.flatnonzero(~np.array(held))
    assert released[0] == 0 and 1000 in released and 1500 in released
    assert not held[1020] and held[1060] and not held[1520] and held[1560]


def test_the_handle_rests_until_coupled() -> None:
    hal = started()
    run(hal, 1000, present=True, coupled=False)
    assert np.all(hal.read(0).v == 0.0) and np.all(hal.read(0).q == 0.0)
    run(hal, 1000, present=True, coupled=True)  # the operator's approach along -x starts
    assert hal.read(0).q[0] < -0.005
