"""Vehicle files and plant presets: the shipped ones load, bad ones fail naming file, key and
what was expected; the controller's belief follows the mismatch block."""
import math
from pathlib import Path

import pytest
import yaml

from companion.base.config import ConfigError, load
from sim_bridge.plant import controller_belief

VEH = Path(__file__).resolve().parent.parent / "configs" / "vehicles"


def write(tmp_path, name, data) -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def vehicle_data(name="hexa_x.yaml"):
    return yaml.safe_load((VEH / name).read_text())


@pytest.mark.parametrize("name", ["hexa_x", "hexa_x_paper", "quad_x"])
def test_shipped_vehicles_load(name):
    v = load("vehicle_truth", name)
    assert len(v.rotors) in (4, 6)


@pytest.mark.parametrize("name", ["matched", "realistic"])
def test_shipped_presets_load(name):
    s = load("plant", name)
    assert s.preset.name == name and s.vehicle_path.exists()


def test_realistic_belief_is_the_paper_vehicle():
    s = load("plant", "realistic")
    b = controller_belief(s)
    v = s.vehicle
    assert v.mass_kg == pytest.approx(1.1 * b.vehicle.mass_kg)
    assert b.vehicle.mass_kg == pytest.approx(1.5)
    assert v.inertia.jzz_kgm2 == pytest.approx(0.9 * b.vehicle.inertia.jzz_kgm2)
    assert b.vehicle.inertia.jzz_kgm2 == pytest.approx(0.053868)
    assert b.vehicle.thrust_max_n == pytest.approx(8.0)
    true_max = v.rotor.thrust_coefficient_n_per_radps2 * v.rotor.speed_max_radps ** 2
    assert true_max == pytest.approx(0.95 * 8.0)
    assert b.vehicle.drag_coefficient_m == pytest.approx(0.01)
    assert b.motor_time_constant_s == pytest.approx(0.03)
    assert [r.spin for r in b.vehicle.rotors] == [r.spin for r in v.rotors]


def test_belief_refuses_tilted_rotors(tmp_path):
    d = vehicle_data()
    d["rotors"][0]["axis"] = [0.0, 0.2, -1.0]
    v = load("vehicle_truth", write(tmp_path, "tilted.yaml", d))
    with pytest.raises(ConfigError, match="axis straight up"):
        controller_belief(v)


BAD_VEHICLES = [
    (lambda d: d["rotor"].update(time_constant_s=-0.03), "rotor.time_constant_s", "greater than or equal to 0"),
    (lambda d: d.update(mass_kg=0.0), "mass_kg", "greater than 0"),
    (lambda d: d.update(mass_kg=-1.5), "mass_kg", "greater than 0"),
    (lambda d: d["inertia"].update(jzz_kgm2=0.0), "inertia.jzz_kgm2", "greater than 0"),
    (lambda d: d["inertia"].update(jxz_kgm2=0.05), "inertia", "positive definite"),
    (lambda d: d["inertia"].update(jzz_kgm2=0.2), "inertia", "triangle inequality"),
    (lambda d: d.update(mass_kg=6.0), "(top level)", "cannot hover this vehicle: m g = 58.86 N"),
    (lambda d: [r.update(spin="cw") for r in d["rotors"]], "(top level)", "zero moment"),
    (lambda d: d.update(rotors=d["rotors"][:2]), "(top level)", "cannot hover"),
    (lambda d: d.update(rotors=[]), "rotors", "at least 1 item"),
    (lambda d: d["rotor"].update(speed_min_radps=2000.0), "rotor", "must be below speed_max_radps"),
    (lambda d: d.update(wingspan_m=1.0), "wingspan_m", "unknown key"),
    (lambda d: d["mismatch"].update(payload=1.1), "mismatch.payload", "unknown key"),
    (lambda d: d["mismatch"].update(mass=0.0), "mismatch.mass", "greater than 0"),
    (lambda d: d["rotors"][0].update(axis=[0, 0, 0]), "rotors.0", "non-zero vector"),
    (lambda d: d["battery"].update(v_empty_per_cell=4.3), "battery", "must be below v_full_per_cell"),
]


def fails_naming(loader, path, key, expected):
    """``loader(path)`` raises a ConfigError naming the file, the key and what was expected."""
    with pytest.raises(ConfigError) as e:
        loader(path)
    msg = str(e.value)
    assert str(path) in msg and f"key '{key}'" in msg and expected in msg, msg


@pytest.mark.parametrize("edit,key,expected", BAD_VEHICLES)
def test_bad_vehicle_fails_on_load(tmp_path, edit, key, expected):
    d = vehicle_data()
    edit(d)
    fails_naming(lambda p: load("vehicle_truth", p), write(tmp_path, "bad.yaml", d), key, expected)


def preset_data():
    return {"name": "t", "vehicle": "hexa_x.yaml",
            "wind": {"mean_ned_mps": [0.0, 3.0, 0.0],
                     "turbulence": {"w20_mps": 3.0, "altitude_m": 5.0}}}


BAD_PRESETS = [
    (lambda d: d["wind"]["turbulence"].update(w20_mps=30.0), "wind.turbulence.w20_mps", "less than or equal to 23.2"),
    (lambda d: d["wind"]["turbulence"].update(w20_mps=-1.0), "wind.turbulence.w20_mps", "greater than 0"),
    (lambda d: d["wind"]["turbulence"].update(altitude_m=1.0), "wind.turbulence.altitude_m",
     "greater than or equal to 3.048"),
    (lambda d: d["wind"]["turbulence"].update(altitude_m=400.0), "wind.turbulence.altitude_m",
     "less than or equal to 304.8"),
    (lambda d: d["wind"]["turbulence"].update(model="von_karman"), "wind.turbulence.model", "dryden_mil_f_8785c"),
    (lambda d: d["wind"].update(mean_ned_mps=[0.0, 0.0, 0.0]), "wind", "needs an advection speed"),
    (lambda d: d["wind"].update(mean_ned_mps=[25.0, 0.0, 0.0]), "wind", "beyond 20 m/s"),
    (lambda d: d["wind"].update(gusts=[{"t_start_s": 1.0, "duration_s": 0.0, "amplitude_ned_mps": [1, 0, 0]}]),
     "wind.gusts.0.duration_s", "greater than 0"),
    (lambda d: d["wind"].update(gusts=[{"t_start_s": 1.0, "duration_s": 1.0, "amplitude_ned_mps": [40, 0, 0]}]),
     "wind.gusts.0", "beyond 30 m/s"),
    (lambda d: d.update(sensors={"gyro": {"delay_s": -0.01}}), "sensors.gyro.delay_s", "greater than or equal to 0"),
    (lambda d: d.update(sensors={"gyro": {"noise_std": [0.1, -0.1, 0.1]}}), "sensors.gyro.noise_std.1",
     "greater than or equal to 0"),
    (lambda d: d.update(sensors={"baro": {}}), "sensors.baro", "unknown key"),
    (lambda d: d.update(fault_kind="loss"), "fault_kind", "'thrust_coefficient' or 'speed_limit'"),
    (lambda d: d.update(substeps=0), "substeps", "greater than or equal to 1"),
]


@pytest.mark.parametrize("edit,key,expected", BAD_PRESETS)
def test_bad_preset_fails_on_load(tmp_path, edit, key, expected):
    d = preset_data()
    edit(d)
    fails_naming(lambda p: load("plant", p), write(tmp_path, "bad_preset.yaml", d), key, expected)


def test_preset_with_a_bad_vehicle_names_both(tmp_path):
    d = vehicle_data()
    d["mass_kg"] = -1.0
    write(tmp_path, "broken.yaml", d)
    p = write(tmp_path, "p.yaml", {"name": "p", "vehicle": "broken.yaml"})
    with pytest.raises(ConfigError) as e:
        load("plant", p)
    msg = str(e.value)
    assert str(p) in msg and "key 'vehicle'" in msg and "broken.yaml" in msg and "mass_kg" in msg


def test_missing_files_are_named():
    with pytest.raises(ConfigError, match="no such plant file"):
        load("plant", "no_such_preset")
    with pytest.raises(ConfigError, match="no such vehicle file"):
        load("vehicle_truth", "no_such_vehicle")


def test_dryden_parameters_follow_the_spec():
    from sim_bridge.plant.wind import dryden_parameters

    t = load("plant", "realistic").preset.wind.turbulence
    p = dryden_parameters(t, 3.0)
    h = t.altitude_m / 0.3048
    assert p["L_w_m"] == pytest.approx(h * 0.3048)
    assert p["L_u_m"] == pytest.approx(h / (0.177 + 0.000823 * h) ** 1.2 * 0.3048)
    assert p["sigma_w_mps"] == pytest.approx(0.1 * t.w20_mps)
    assert p["sigma_u_mps"] == pytest.approx(0.1 * t.w20_mps / (0.177 + 0.000823 * h) ** 0.4)
    assert math.isclose(p["V_mps"], 3.0)
