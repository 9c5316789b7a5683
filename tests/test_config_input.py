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
