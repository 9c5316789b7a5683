"""Config input a user writes by hand: partial tables keep their defaults; a file that is not UTF-8 exits 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.cli import main
from hil.config import load_config
from hil.errors import ConfigError


def test_a_partial_bus_table_keeps_the_other_defaults(tmp_path: Path) -> None:
    p = tmp_path / "partial.toml"
    p.write_text("[bus.ctrl]\nport = 43200\n[bus.wiring]\ninterface_address = \"10.1.2.3\"\nhop_limit = 1\n")
    cfg = load_config(p)
    assert cfg.bus.ctrl.port == 43200 and cfg.bus.ctrl.channel == "vcan0" and cfg.bus.ctrl.fd is True
    # The README's recipe for a stack over hosts: only the address and the hop limit change.
    assert (cfg.bus.wiring.interface_address, cfg.bus.wiring.hop_limit) == ("10.1.2.3", 1)
    assert (cfg.bus.wiring.port, cfg.bus.wiring.channel) == (43111, "vcan1")


def test_a_partial_bus_table_still_checks_its_keys(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[bus.ctrl]\nport = 80\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert exc.value.key == "bus.ctrl.port"


def test_a_config_that_is_not_utf8_exits_2_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    p = tmp_path / "latin1.toml"
    p.write_bytes('[run]\nscheme = "CT3"  # r\xe9glage\n'.encode("latin-1"))
    assert main(["simulate", str(p), "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(p) in err[0] and "UTF-8" in err[0]
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("command", ["run", "node"])
def test_a_base_config_that_is_not_utf8_exits_2_naming_it(command: str, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    """The file named is the one that is not UTF-8 (here the shared config a host's config names as base)."""
    bad = tmp_path / "stack.toml"
    bad.write_bytes('[run]\ntrajectory = "step"  # \xe9tape\n'.encode("latin-1"))
    host = tmp_path / "host_a.toml"
    host.write_text('base = "stack.toml"\n[bus.ctrl]\nport = 43200\n')
    out = tmp_path / "never"
    argv = ["run", str(host), "--out", str(out), "--rerun", "off"] if command == "run" else \
        ["node", "plant", "--config", str(host), "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad.resolve()) in err[0] and "UTF-8" in err[0], err
    assert not out.exists()


def test_a_variant_config_states_only_what_it_changes(tmp_path: Path) -> None:
    (tmp_path / "base.toml").write_text('[run]\nscheme = "RCT2"\nseed = 4\n[plant]\nviscous_nms = [1, 1, 1, 0, 0, 0]\n')
    (tmp_path / "v.toml").write_text('base = "base.toml"\n[run]\nseed = 7\n')
    cfg = load_config(tmp_path / "v.toml")
    assert (cfg.run.scheme, cfg.run.seed, cfg.plant.viscous_nms[0]) == ("RCT2", 7, 1.0)
    (tmp_path / "loop.toml").write_text('base = "loop.toml"\n')
    with pytest.raises(ConfigError) as exc:
        load_config(tmp_path / "loop.toml")
    assert exc.value.key == "base"


def test_a_host_config_over_a_shared_one_keeps_the_shared_bus_keys(tmp_path: Path) -> None:
    """The README's recipe for a stack over hosts: a shared config, and per host a file with `base` that
    sets only its bus address; the base's other `[bus.ctrl]` keys (here the port) stay."""
    (tmp_path / "stack.toml").write_text('[run]\ntrajectory = "step"\n[bus.ctrl]\nport = 43300\nfd = true\n'
                                         '[bus.wiring]\nport = 43301\n')
    (tmp_path / "host_a.toml").write_text('base = "stack.toml"\n[bus.ctrl]\ninterface_address = "10.77.0.1"\n'
                                          'hop_limit = 1\n[bus.wiring]\ninterface_address = "10.77.0.1"\n'
                                          'hop_limit = 1\n')
    shared, host = load_config(tmp_path / "stack.toml"), load_config(tmp_path / "host_a.toml")
    assert (host.bus.ctrl.port, host.bus.wiring.port, host.run.trajectory) == (43300, 43301, "step")
    assert (host.bus.ctrl.interface_address, host.bus.ctrl.hop_limit) == ("10.77.0.1", 1)
    a, b = shared.model_dump(), host.model_dump()
    for name in ("ctrl", "wiring"):
        for key in ("interface_address", "hop_limit"):
            del a["bus"][name][key], b["bus"][name][key]
    assert a == b


# A bad `[[faults]]` entry (after a good one, so the index is checked too): its text, the key the line names.
GOOD_FAULT = '[[faults]]\nkind = "babble"\nevery_us = 100.0\n'
BAD_FAULTS = {
    "unknown-kind": ('kind = "meteor"\n', "faults.1.kind"),
    "no-kind": ("every_us = 100.0\n", "faults.1.kind"),
    "unknown-frame": ('kind = "babble"\nframe = "SYNCC"\nevery_us = 100.0\n', "faults.1.frame"),
    "negative-at-s": ('kind = "babble"\nat_s = -0.5\nevery_us = 100.0\n', "faults.1.babble.at_s"),
    "negative-at-cycle": ('kind = "bitrate"\nbitrate = 500000\nat_cycle = -3\n', "faults.1.bitrate.at_cycle"),
    "negative-duration": ('kind = "bitrate"\nbitrate = 500000\nduration_s = -0.1\n', "faults.1.bitrate.duration_s"),
    "probability-above-1": ('kind = "bitrate"\nbitrate = 500000\nprobability = 1.01\n',
                            "faults.1.bitrate.probability"),
    "negative-probability": ('kind = "babble"\nevery_us = 100.0\nprobability = -0.1\n',
                             "faults.1.babble.probability"),
}
COMMANDS = {
    "simulate": lambda p, out: ["simulate", str(p), "--out", str(out)],
    "run": lambda p, out: ["run", str(p), "--out", str(out), "--rerun", "off"],
    "node": lambda p, out: ["node", "plant", "--config", str(p), "--out", str(out)],
}


@pytest.mark.parametrize(("case", "command"), [*((c, "simulate") for c in sorted(BAD_FAULTS)),
                                               *((c, cmd) for c in ("unknown-kind", "probability-above-1")
                                                 for cmd in ("run", "node"))])
def test_a_bad_fault_exits_2_naming_its_key(case: str, command: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture) -> None:
    """Every command that reads a config refuses a bad fault before it starts anything."""
    text, key = BAD_FAULTS[case]
    p = tmp_path / "faults.toml"
    p.write_text(f'[run]\ntrajectory = "step"\n{GOOD_FAULT}[[faults]]\n{text}')
    out = tmp_path / "never"
    assert main(COMMANDS[command](p, out)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f" {key}: " in err[0], err
    assert not out.exists()
