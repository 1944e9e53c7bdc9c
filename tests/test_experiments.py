"""Lockstep experiments: configuration, determinism, and the paper's section 5 expectations."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim import experiments
from sim.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "sim", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def test_config_file_overrides_documented_keys(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(
        "duration = 1.5\n[slave.friction]\ncoulomb = [0.5, 0.25]\nstiction = [0.6, 0.3]\n"
        "[environment_presets.aluminum]\nstiffness = 3.0e5\n[network]\ndelay_ms = 2\n"
        "[control]\nkp = 150\n[operator]\ntarget_force = 3\n"
    )
    config = load_config(path)
    assert config.duration == 1.5
    assert config.slave.friction.coulomb == (0.5, 0.25)
    assert config.environment_presets["aluminum"].stiffness == 3.0e5
    assert config.environment_presets["aluminum"].damping == 30.0  # untouched keys keep preset
    assert config.network.delay_ms == 2.0
    assert config.control.kp == 150.0
    assert config.operator.target_force == 3.0


@pytest.mark.parametrize("text, message", [
    ("[slave]\nfrcition = 1\n", "slave.frcition: unknown key"),
    ("[control]\nkp = 'high'\n", "control.kp: must be a number"),
    ("[network]\nloss = 1.5\n", "network.loss: must be in"),
    ("[slave.friction]\nstiction = [0.1, 0.1]\n", "stiction: must be >= coulomb"),
    ("environments = ['granite']\n", "unknown 'granite'"),
    ("duration = \n", "not valid TOML"),
])
def test_bad_config_is_refused_with_the_key_named(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_cli_reports_bad_config_without_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[slave]\nfrcition = 1\n")
    result = run_cli("experiments", "--config", str(path), "--out", str(tmp_path / "o"))
    assert result.returncode == 2
    assert "unknown key" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "o").exists()


def test_same_seed_gives_identical_summary(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text("duration = 1.6\narchitectures = ['four-channel']\nmbfc = [true]\n"
                    "environments = ['aluminum']\n[network]\njitter_ms = 0.8\nloss = 0.05\n")
    outs = []
    for name in ("a", "b"):
        result = run_cli("experiments", "--config", str(path), "--out", str(tmp_path / name),
                         "--jobs", "1")
        assert result.returncode == 0, result.stderr
        outs.append((tmp_path / name / "summary.json").read_bytes())
    assert outs[0] == outs[1]
    summary = json.loads(outs[0])
    assert summary["runs"][0]["messages_lost"] > 0  # the loss really was simulated
    other = run_cli("experiments", "--config", str(path), "--out", str(tmp_path / "c"),
                    "--jobs", "1", "--seed", "7")
    assert other.returncode == 0
    assert (tmp_path / "c" / "summary.json").read_bytes() != outs[0]


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    """The full section 5 matrix with the shipped defaults (about 10 s on two cores)."""
    config = load_config()
    results = experiments.run_matrix(config, jobs=2)
    out = tmp_path_factory.mktemp("matrix")
    experiments.write_outputs(config, results, out)
    runs = {(r.spec.architecture, r.spec.mbfc, r.spec.environment): r.metrics for r in results}
    return runs, out


def test_summary_and_plots_are_written(matrix):
    runs, out = matrix
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["runs"]) == 8
    required = {"architecture", "mbfc", "environment", "force_tracking_ratio",
                "rms_position_error_mm", "contact_stable", "peak_contact_force_N",
                "free_space_operator_force_N", "min_slave_port_energy_J"}
    for run in summary["runs"]:
        assert required <= set(run)
        assert run["architecture"] in ("position-position", "four-channel")
        assert run["environment"] in ("foam", "aluminum")
    for arch in ("position-position", "four-channel"):
        png = out / f"impact_{arch}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_friction_calibration_matches_the_paper(matrix):
    """Without MBFC, position-position contact force settles ~50 % below the operator's (foam)."""
    runs, _ = matrix
    assert 0.4 <= runs[("position-position", False, "foam")]["force_tracking_ratio"] <= 0.6


def test_mbfc_gives_force_tracking_with_position_position(matrix):
    runs, _ = matrix
    for env in ("foam", "aluminum"):
        assert runs[("position-position", True, env)]["force_tracking_ratio"] == pytest.approx(
            1.0, abs=0.02)


def test_mbfc_removes_the_free_space_force(matrix):
    runs, _ = matrix
    for arch in ("position-position", "four-channel"):
        off = runs[(arch, False, "foam")]["free_space_operator_force_N"]
        on = runs[(arch, True, "foam")]["free_space_operator_force_N"]
        assert off > 0.5  # N: the operator drags the friction without MBFC
        assert abs(on) < 0.1 * off


def test_mbfc_reduces_four_channel_position_error_on_foam(matrix):
    runs, _ = matrix
    off = runs[("four-channel", False, "foam")]["rms_position_error_mm"]
    on = runs[("four-channel", True, "foam")]["rms_position_error_mm"]
    assert on < off / 2.0


def test_contact_stability_as_in_the_paper(matrix):
    runs, _ = matrix
    for mbfc in (False, True):
        assert runs[("position-position", mbfc, "foam")]["contact_stable"]
        assert runs[("position-position", mbfc, "aluminum")]["contact_stable"]
        assert runs[("four-channel", mbfc, "foam")]["contact_stable"]
        assert not runs[("four-channel", mbfc, "aluminum")]["contact_stable"]


def test_slave_port_stays_passive_with_mbfc(matrix):
    """min E(t) of eq. 5: the MBFC slave port does not give out net energy (up to the 1 kHz
    sampling of a noisy, filtered force sensor, which the README quantifies)."""
    runs, _ = matrix
    for key, run in runs.items():
        if key[1]:
            assert run["min_slave_port_energy_J"] >= -1e-3, key


def test_stated_disagreement_aluminum_calibration(matrix):
    """README, 'Where the simulation disagrees': on aluminum without MBFC the arm sticks at
    impact, so the contact force is set by the impact, not by friction's 50 % deficit."""
    runs, _ = matrix
    ratio = runs[("position-position", False, "aluminum")]["force_tracking_ratio"]
    assert 0.6 < ratio < 0.95


def test_config_is_not_mutated_by_a_run():
    config = load_config()
    before = dataclasses.asdict(config)
    short = dataclasses.replace(config, duration=0.3)
    experiments.run_one(short, experiments.RunSpec("position-position", True, "foam"))
    assert dataclasses.asdict(config) == before


def test_matrix_refuses_a_gain_above_mbfcs_bound_before_running():
    from common.config import ConfigError as CommonConfigError

    config = load_config()
    config = dataclasses.replace(config, control=dataclasses.replace(config.control, kv=200.0))
    with pytest.raises(CommonConfigError, match="Largest admissible kv"):
        experiments.run_matrix(config, jobs=2)
    without_mbfc = dataclasses.replace(config, mbfc=(False,), duration=0.2,
                                       architectures=("position-position",),
                                       environments=("foam",))
    assert len(experiments.run_matrix(without_mbfc)) == 1  # K_v unused: nothing to refuse


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning", "ignore:invalid:RuntimeWarning")
def test_a_diverging_run_raises_run_failed_instead_of_reporting_nan(monkeypatch):
    monkeypatch.setattr(experiments, "check_experiment_gains", lambda config: None)
    config = load_config()
    config = dataclasses.replace(config, duration=1.0,
                                 control=dataclasses.replace(config.control, kv=1000.0))
    with pytest.raises(experiments.RunFailed, match="non-finite torque at t ="):
        experiments.run_one(config, experiments.RunSpec("position-position", True, "aluminum"))
