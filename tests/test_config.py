"""Config: unknown keys and bad values are refused, naming key and value."""

from pathlib import Path

import pytest

from zenpickd import config as cfgmod
from zenpickd.config import ConfigError, parse, parse_override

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


@pytest.mark.parametrize("over, key", [
    ({"gantry": {"chute": [0.75, 2.5, 0.45]}}, "gantry.chute.y = 2.5: outside gantry.travel.y"),
    ({"gantry": {"safe_z": 3.0}}, "gantry.safe_z = 3: outside gantry.travel.z"),
    ({"gantry": {"park": [0.75, 1.3, -0.1]}}, "gantry.park.z = -0.1: outside gantry.travel.z"),
    ({"picking": {"lift_height": 1.2}}, "picking.lift_height = 1.2: outside gantry.travel.z"),
    ({"grid": {"x0": 1.0}}, "grid: x from 1 to 2.5 m is not under gantry.travel.x"),
    ({"calibration": {"z_range": [0.05, 0.95]}}, "calibration.z_range[1] = 0.95: outside"),
    ({"gantry": {"travel": {"z": [0.5, 0.2]}}}, "travel.z = [0.5, 0.2]: need finite min < max"),
])
def test_geometry_outside_the_gantrys_travel_is_refused_naming_the_key(over, key):
    with pytest.raises(ConfigError) as e:
        parse(over)
    assert key in str(e.value)


@pytest.mark.parametrize("key, value", [("gantry.v_xy", "inf"), ("gantry.a_z", "nan"),
                                        ("picking.belt_speed", "inf")])
def test_infinite_or_nan_numbers_are_refused(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        parse(parse_override(f"{key}={value}"))


def test_a_rule_across_keys_names_them_without_printing_the_config():
    with pytest.raises(ConfigError) as e:
        parse({"gripper_geometry": {"max_opening": 0.8}, "cell": {"name": "secret-cell"}})
    msg = str(e.value)
    assert "gripper_geometry.max_opening = 0.8: must be < 2 x gripper_geometry.finger_length" \
        in msg
    assert "secret-cell" not in msg and len(msg) < 200


@pytest.mark.parametrize("zr, key", [([0.05, 0.79], "calibration.z_range[1] = 0.79: the gantry "
                                                    "would go to 0.82 m"),
                                     ([0.02, 0.3], "calibration.z_range[0] = 0.02: the sphere's "
                                                   "bottom would be -0.005 m")])
def test_the_calibration_volume_counts_the_sphere(zr, key):
    with pytest.raises(ConfigError) as e:
        parse({"calibration": {"z_range": zr}})
    assert key in str(e.value)
