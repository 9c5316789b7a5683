"""`hil simulate`: the files it writes, its overrides, and its one-line config errors (exit 2)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.config import DEFAULT_CONFIG
from hil.errors import EXIT_CONFIG
from hil.sim import trace

HIL = Path(sys.executable).parent / "hil"


def _simulate(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(["simulate", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_simulate_writes_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = _simulate(capsys, "--out", str(tmp_path / "run"))
    assert rc == 0, err
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["scheme"] == "CT3" and s["trajectory"] == "T1"
    for key in ("max_pos_error_rad", "max_vel_error_rad_s"):
        assert len(s[key]) == 6 and all(isinstance(x, float) and x >= 0 for x in s[key])
    assert s["deadline"]["misses"] == 0
    assert {n["name"] for n in s["nodes"]} >= {"supervisor", "dynamics", "plant", "joint_1", "joint_6"}
    tr = trace.load(tmp_path / "run" / trace.TRACES_FILE)
    assert tr["q_true"].shape == (1752, 6)
    # The summary is the traces' own.
    np.testing.assert_allclose(s["max_pos_error_rad"], trace.tracking_errors(tr)[0], rtol=0, atol=0)
    assert "summary.json" in out


def test_simulate_overrides(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _simulate(capsys, str(DEFAULT_CONFIG), "--scheme", "RCT2", "--trajectory", "complex",
                           "--out", str(tmp_path))
    assert rc == 0, err
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["scheme"] == "RCT2" and s["trajectory"] == "complex"
    assert s["cycles"] == 2001  # the complex trajectory is 4 s long
    assert len(s["max_pos_error_rad"]) == 6 and len(s["max_vel_error_rad_s"]) == 6


def test_bad_cli_scheme_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--scheme", "CT9", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "--scheme" in capsys.readouterr().err


# (TOML text, or None for "no such file"; the key the one error line must name)
BAD = {
    "unknown_key": ('[run]\nschem = "CT3"\n', "run.schem"),
    "unknown_section": ('[plnt]\nsubsteps = 8\n', "plnt"),
    "wrong_type": ('[plant]\nsubsteps = "eight"\n', "plant.substeps"),
    "wrong_type_numeric_string": ('[plant]\nsubsteps = "8"\n', "plant.substeps"),
    "wrong_type_bool": ('[plant]\nencoder_quantization = "yes"\n', "plant.encoder_quantization"),
    "out_of_range": ("[plant]\nsubsteps = 0\n", "plant.substeps"),
    "out_of_range_element": ("[plant]\nmode_damping = [0.1, 0.1, 0.1, 0.1, 0.1, -1.0]\n", "plant.mode_damping"),
    "substeps_unstable": ("[plant]\nsubsteps = 2\namp_time_constant_s = 0.0003\n", "plant.substeps"),
    "negative_deadline": ("[timing]\ndeadline_us = -5.0\n", "timing.deadline_us"),
    "per_joint_length": ("[plant]\nmass_error = [0.0, 0.0]\n", "plant.mass_error"),
    "gain_length": ("[controller]\nkp = [1.0, 2.0, 3.0]\n", "controller.kp"),
    "unknown_scheme": ('[run]\nscheme = "CT4"\n', "run.scheme"),
    "step_joint_range": ('[run]\ntrajectory = "step"\n[trajectory]\nstep_joint = 9\n', "trajectory.step_joint"),
    "missing_drive": ('[arm]\ndrive = "nope.toml"\n', "arm.drive"),
    "ideal_wire_quantized": ('[sim]\nwire = "ideal"\n', "sim.wire"),
    "base_dir": ('base_dir = "/tmp"\n', "base_dir"),
    "negative_gain": ("[controller]\nkv = [12.6, 15.2, 40.0, 106.0, 69.3, -1.0]\n", "controller.kv"),
    "deadline_past_period": ("[timing]\ndeadline_us = 3000.0\n", "timing.deadline_us"),
    "unquantized_on_dbc_wire": ("[plant]\nencoder_quantization = false\n", "plant.encoder_quantization"),
    "overdamped_mode_unstable": ("[plant]\nsubsteps = 1\nmode_hz = [200.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n"
                                 "mode_damping = [2.0, 0.1, 0.1, 0.1, 0.1, 0.1]\n", "plant.substeps"),
    "stiff_friction": ("[plant]\nviscous_nms = [0.0, 0.0, 0.0, 0.0, 0.0, 5.0]\n", "plant.viscous_nms"),
    "amplitude_past_encoder": ('[trajectory]\ncomplex_amplitude_rad = [4.0, 1.0, 1.0, 1.0, 1.0, 1.0]\n',
                               "trajectory.complex_amplitude_rad"),
    "bad_syntax": ('[run\nscheme = "CT3"\n', "bad.toml"),
    "missing_file": (None, "absent.toml"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_config_exits_2_with_one_line(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text, key = BAD[case]
    path = tmp_path / ("absent.toml" if text is None else "bad.toml")
    if text is not None:
        path.write_text(text)
    rc, _, err = _simulate(capsys, str(path), "--out", str(tmp_path / "run"))
    assert rc == EXIT_CONFIG
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("hil: config error: ")
    assert key in lines[0]
    assert not (tmp_path / "run" / "summary.json").exists()


def test_console_script(tmp_path: Path) -> None:
    """The installed `hil` entry point: same exit code and single line as in-process."""
    if not HIL.exists():
        pytest.skip(f"{HIL} not installed")
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nsubsteps = 0\n")
    p = subprocess.run([str(HIL), "simulate", str(bad), "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "plant.substeps" in p.stderr


def test_node_with_unknown_role_exits_2_naming_it(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["node", "joint_7", "--config", str(DEFAULT_CONFIG)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EXIT_CONFIG
    assert len(err) == 1 and "joint_7" in err[0] and "ROLE" in err[0]


def test_run_refuses_the_ideal_wire_and_starts_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "ideal.toml"
    cfg.write_text('[sim]\nwire = "ideal"\n[plant]\nencoder_quantization = false\ndac_quantization = false\n')
    rc = main(["run", str(cfg), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EXIT_CONFIG
    assert len(err) == 1 and "sim.wire" in err[0]
    assert not (tmp_path / "run").exists()


def test_simulate_runs_a_realtime_config_on_the_virtual_timeline(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "rt.toml"
    cfg.write_text('[run]\nmode = "realtime"\ntrajectory = "step"\n[trajectory]\nstep_duration_s = 0.1\n')
    rc, _, _ = _simulate(capsys, str(cfg), "--out", str(tmp_path / "run"))
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert rc == 0 and s["mode"] == "lockstep"
    tr = trace.load(tmp_path / "run" / trace.TRACES_FILE)
    assert np.isfinite(tr["u"]).all()  # every cycle ran


def test_simulate_prints_faults_and_reactions(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A run with a fault prints what was injected, when it was detected and what the run did."""
    from hil.config import CONFIGS

    rc, out, err = _simulate(capsys, str(CONFIGS / "faults" / "encoder_glitch.toml"),
                             "--out", str(tmp_path / "run"), "--rerun", "off")
    assert rc == 0, err
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    f = s["faults"][0]
    assert "faults" in out and "encoder_glitch" in out
    assert f"{f['detected_cycle']} ({f['detection_latency_cycles']})" in out
    stop = next(e for e in s["events"] if e["kind"] == "run" and e["text"].startswith("stop"))
    assert f"cycle {stop['cycle']:>5}  run" in out
