"""Configuration: defaults, TOML, environment and --cfg layering; bad values named and refused."""

from __future__ import annotations

import argparse
import dataclasses
import math

import pytest

from nabrt.common.cli_args import add_config_args, add_zenoh_args, config_from_args
from nabrt.common.config import Config, ConfigError, config_keys, load_config


def test_defaults_match_design():
    cfg = load_config(env={})
    assert cfg.car.l_r_m == pytest.approx(1.738)
    assert cfg.car.l_f_m == pytest.approx(1.058)
    assert cfg.limits.a_r_mps2 == (-5.0, 3.0)
    assert cfg.limits.a_h_mps2 == (-5.0, 3.0)
    assert cfg.limits.omega_h_max_radps == pytest.approx(math.pi / 6)
    assert cfg.grid.horizon_s == 2.0
    assert cfg.negotiation.n_controllers == 200
    assert cfg.negotiation.delta == 0.9


def test_layering_file_env_override(tmp_path):
    path = tmp_path / "nabrt.toml"
    path.write_text('[grid]\nhorizon_s = 3.0\nshape = [21, 21, 11, 7, 7]\n[zenoh]\nmode = "peer"\n')
    env = {"NABRT_GRID_HORIZON_S": "2.5", "NABRT_ZENOH_CONNECT": "tcp/127.0.0.1:9000,tcp/127.0.0.1:9001"}
    cfg = load_config(path, overrides=["negotiation.delta=0.8"], env=env)
    assert cfg.grid.shape == (21, 21, 11, 7, 7)
    assert cfg.grid.horizon_s == 2.5  # env beats file
    assert cfg.zenoh.mode == "peer"
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001")
    assert cfg.negotiation.delta == 0.8
    cfg2 = load_config(path, overrides=["grid.horizon_s=1.5"], env=env)
    assert cfg2.grid.horizon_s == 1.5  # --cfg beats env


@pytest.mark.parametrize(
    "item, fragment",
    [
        ("grid.horizon_s=-1", "grid.horizon_s"),
        ("grid.shape=21,21,11", "5 values"),
        ("limits.a_h_mps2=3,-5", "ascending"),
        ("solver.accuracy=ultra", "one of"),
        ("negotiation.delta=nan", "negotiation.delta"),
        ("negotiation.n_controllers=abc", "integer"),
        ("grid.bogus=1", "unknown config key"),
        ("noequals", "key=value"),
    ],
)
def test_bad_values_are_refused_with_the_key(item, fragment):
    with pytest.raises(ConfigError, match=fragment):
        load_config(overrides=[item], env={})


def test_bad_file_and_section(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml", env={})
    bad = tmp_path / "bad.toml"
    bad.write_text("[nosuch]\nx = 1\n")
    with pytest.raises(ConfigError, match="unknown config section"):
        load_config(bad, env={})
    broken = tmp_path / "broken.toml"
    broken.write_text("[grid\n")
    with pytest.raises(ConfigError, match="broken.toml"):
        load_config(broken, env={})


def test_frozen_and_round_trip():
    cfg = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.grid.horizon_s = 1.0  # type: ignore[misc]
    flat = {f"{s}.{k}": v for s, sec in cfg.to_dict().items() for k, v in sec.items()}
    assert set(flat) == set(config_keys())
    assert Config().replace(flat) == cfg


def test_env_names_are_unambiguous():
    names = ["NABRT_" + k.upper().replace(".", "_") for k in config_keys()]
    assert len(names) == len(set(names))


def test_cli_flags_override_everything(monkeypatch):
    parser = argparse.ArgumentParser()
    add_config_args(parser)
    add_zenoh_args(parser)
    monkeypatch.setenv("NABRT_ZENOH_CONNECT", "tcp/127.0.0.1:9000")
    args = parser.parse_args(["--connect", "tcp/127.0.0.1:7555", "--cfg", "grid.horizon_s=1.0"])
    cfg = config_from_args(args)
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7555",)
    assert cfg.grid.horizon_s == 1.0
