"""Config loading: wrong keys, types and ranges fail at load with the file and key named."""
import pytest

from companion.base.config import load
from companion.base.config import (CONFIG_DIR, ConfigError, ScenarioConfig, VehicleConfig, read_yaml, validate)


def test_shipped_configs_load():
    v = load("vehicle")
    assert v.n_motors == 6 and v.mass_kg == 1.5 and v.dt_s == 0.01
    for name in ("lemniscate", "hover", "waypoints", "asymmetric"):
        load("scenario", name)
    for preset in ("paper", "default"):
        c = load("controller", preset)
        assert c.horizon_np == 100 and c.horizon_nc == 1
    assert load("controller", "paper").state_constraint == "first"


def test_every_shipped_file_parses_as_the_pure_python_loader_reads_it():
    """read_yaml uses libyaml's parser where it is built in: it must read every shipped file into the
    very data PyYAML's own safe loader gives."""
    import yaml

    files = sorted(CONFIG_DIR.rglob("*.yaml"))
    assert len(files) > 20
    for f in files:
        assert read_yaml(f) == yaml.safe_load(f.read_text()), f


def test_read_yaml_hands_out_copies(tmp_path):
    """A file's text is parsed once per process; what one caller changes never reaches the next, and
    a file rewritten with new text is read anew."""
    p = tmp_path / "a.yaml"
    p.write_text("a: {b: [1, 2]}\n")
    d = read_yaml(p)
    d["a"]["b"].append(3)
    assert read_yaml(p) == {"a": {"b": [1, 2]}}
    p.write_text("a: {b: [4]}\n")
    assert read_yaml(p) == {"a": {"b": [4]}}


def test_unknown_key_named(tmp_path):
    d = read_yaml("configs/hexacopter.yaml")
    d["mass"] = 2.0
    with pytest.raises(ConfigError, match=r"veh.yaml: key 'mass': unknown key"):
        validate(VehicleConfig, d, "veh.yaml")


def test_out_of_range_named():
    d = read_yaml("configs/hexacopter.yaml")
    d["rotors"][2]["spin"] = "sideways"
    d["mass_kg"] = -1
    with pytest.raises(ConfigError) as e:
        validate(VehicleConfig, d, "veh.yaml")
    assert "key 'mass_kg'" in str(e.value) and "key 'rotors.2.spin'" in str(e.value)


def test_cannot_lift():
    d = read_yaml("configs/hexacopter.yaml")
    d["mass_kg"] = 10.0
    with pytest.raises(ConfigError, match="cannot lift"):
        validate(VehicleConfig, d, "veh.yaml")


def test_bad_yaml_and_missing_file(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load("scenario", p)
    with pytest.raises(ConfigError, match="no such scenario file"):
        load("scenario", tmp_path / "nope.yaml")


def test_scenario_checks():
    with pytest.raises(ConfigError, match="fault steps must be in time order"):
        validate(ScenarioConfig, {"name": "a", "duration_s": 5, "reference": {"type": "hover"},
                                  "actuator_faults": [{"t_s": 3, "theta": [0] * 6}, {"t_s": 1, "theta": [0] * 6}]})
    with pytest.raises(ConfigError, match=r"key 'actuator_faults.0.theta.1'"):
        validate(ScenarioConfig, {"name": "a", "duration_s": 5, "reference": {"type": "hover"},
                                  "actuator_faults": [{"t_s": 3, "theta": [0, 1.5, 0, 0, 0, 0]}]})
    with pytest.raises(ConfigError, match="reference"):
        validate(ScenarioConfig, {"name": "a", "duration_s": 5, "reference": {"type": "spiral"}})


def test_controller_preset_errors():
    with pytest.raises(ConfigError, match="no such preset"):
        load("controller", "nonexistent")


def test_horizon_consistency():
    from companion.base.config import NMPCConfig
    with pytest.raises(Exception, match="horizon_nc"):
        NMPCConfig(horizon_np=5, horizon_nc=10)
