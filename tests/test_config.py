"""Config: unknown keys and bad values are refused, naming key and value."""

from pathlib import Path

import pytest

from zenpickd import config as cfgmod

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_configs_parse():
    sim = cfgmod.load(ROOT / "config" / "sim.toml")
    assert sim.camera.backend == "sim" and sim.learning.lockstep
    # relative paths resolve against the config file's folder
    assert sim.cell.state_dir == (ROOT / "var" / "sim").resolve()
    real = cfgmod.load(ROOT / "config" / "zenpickd.toml")
    assert real.gantry.backend == "canopen" and not real.cell.autostart


def test_unknown_key_is_named(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[picking]\nn_samples = 200\n')
    with pytest.raises(cfgmod.ConfigError, match=r"unknown key 'picking\.n_samples'.*200"):
        cfgmod.load(p)


def test_bad_value_is_named(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[grid]\ncell = -0.005\n')
    with pytest.raises(cfgmod.ConfigError, match=r"grid\.cell = -0\.005"):
        cfgmod.load(p)
    p.write_text('[cell]\nmode = "sideways"\n')
    with pytest.raises(cfgmod.ConfigError, match=r"cell\.mode = 'sideways'"):
        cfgmod.load(p)


def test_bad_toml_and_missing_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[grid\n")
    with pytest.raises(cfgmod.ConfigError, match="not valid TOML"):
        cfgmod.load(p)
    with pytest.raises(cfgmod.ConfigError, match="no such config file"):
        cfgmod.load(tmp_path / "absent.toml")


def test_systemd_directories_are_the_defaults(monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/zenpickd")
    monkeypatch.setenv("RUNTIME_DIRECTORY", "/run/zenpickd")
    cfg = cfgmod.parse({})
    assert cfg.db_path == Path("/var/lib/zenpickd/attempts.sqlite")
    assert cfg.socket_path == Path("/run/zenpickd/zenpickd.sock")


def test_geometry_cross_check():
    with pytest.raises(cfgmod.ConfigError, match="max_opening"):
        cfgmod.parse({"gripper_geometry": {"finger_length": 0.1, "max_opening": 0.3}})
