"""The rotor-level plant against an independent implementation: rotorpy's ``Multirotor``.

Both fly from the same state with the same random rotor-speed sequence for 5 s; positions must
agree within 1 cm and attitudes within 0.5 deg, with drag and motor lag on and off.

Frames and conventions (read from rotorpy's ``vehicles/multirotor.py``):

- rotorpy's world is z-up (gravity ``[0, 0, -m g]``) and ENU: its own PX4 bridge
  (``vehicles/px4_multirotor.py``) reads x as east, y as north; its body frame is FLU (rotor
  thrust along body +z). Ours: world NED, body FRD. We map
  ``p_enu = M p_ned`` with ``M = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]`` (x east, y north, z up; a
  proper rotation, det M = +1) and FRD -> FLU by ``Df = diag(1, -1, -1)``. Attitudes:
  ``R_enu_flu = M R_ned_frd Df``; body rates ``w_flu = Df w_frd``; rotor positions likewise
  ``r_flu = Df r_frd``.
- rotorpy's quaternion is scalar-last [x, y, z, w] (scipy); ours scalar-first [w, x, y, z].
- rotorpy's yaw moment per rotor is ``rotor_dir k_m w^2`` about FLU +z. Ours is ``-s k_Q w^2 a``
  with ``a`` the thrust axis (FLU +z) and s = +1 for a counter-clockwise rotor, so
  ``rotor_dir = -s`` (ccw -> -1).
- Drag: rotorpy's parasitic drag ``-|v| diag(c_D) v`` (body axes) is our quadratic body drag
  (the FRD <-> FLU sign flips cancel on a diagonal); its rotor drag ``-w diag(k_d, k_d, k_z) v_hub``
  is our in-plane ``k_d`` and axial ``k_z`` terms. Its translational lift ``k_h`` and flapping
  ``k_flap`` are set to zero: our plant has neither.
- Motor lag: rotorpy integrates ``w' = (w_cmd - w) / tau_m`` inside the ODE, as we do. Without
  lag (our time constant 0: w = w_sp at once) rotorpy is handed rotor speeds equal to the command
  at the start of every step, so its lag term is zero.
- Wind: rotorpy's state carries a wind vector (held here); ours is the preset's mean wind.
- rotorpy integrates with scipy's DOP853 at tight tolerances (a keyword argument of its
  constructor), so the comparison measures our RK4 at the production dt (0.01 s, 4 sub-steps)
  against an accurate solution of the same equations.

rotorpy's ``Multirotor`` packs four rotor speeds; the hexacopter flies in a subclass that only
widens that packing (``_pack_state``) and sets the six-rotor geometry after construction (its
constructor inverts a 4 x n allocation it needs only for other control abstractions).
"""
import numpy as np
import pytest

rotorpy_mr = pytest.importorskip("rotorpy.vehicles.multirotor")
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from companion.base.config import load
from sim_bridge.plant import RotorPlant  # noqa: E402
from sim_bridge.plant.config import PlantPreset, PlantSetup, WindConfig  # noqa: E402

M = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
DF = np.diag([1.0, -1.0, -1.0])
DT, T_END = 0.01, 5.0
WIND_NED = np.array([1.5, -2.0, 0.3])


class MultirotorN(rotorpy_mr.Multirotor):
    """rotorpy's Multirotor for any number of rotors: its ``step`` packs a fixed four rotor
    speeds, so this one packs them all and integrates rotorpy's own derivative (``_s_dot_fn``:
    wrench, rigid body and motor lag unchanged) the same way."""

    def step(self, state, control, t_step):
        cmd = np.clip(self.get_cmd_motor_speeds(state, control), self.rotor_speed_min, self.rotor_speed_max)
        s = np.concatenate([state["x"], state["v"], state["q"], state["w"], state["wind"],
                            state["rotor_speeds"]]).astype(float)
        sol = solve_ivp(lambda t, y: self._s_dot_fn(t, y, cmd), (0.0, t_step), s, **self.integrator_kwargs)
        out = self._unpack_state(sol["y"][:, -1].copy())
        out["q"] = out["q"] / np.linalg.norm(out["q"])
        return out


def vehicle(name, drag, lag):
    v = load("vehicle_truth", name)
    rotor = v.rotor.model_copy(update={
        "time_constant_s": 0.03 if lag else 0.0,
        "drag_coefficient_n_per_radps_mps": 8.06e-5 if drag else 0.0,
        "axial_drag_coefficient_n_per_radps_mps": 4.0e-5 if drag else 0.0})
    body = v.body_drag.model_copy(update={"linear_n_per_mps": [0.0, 0.0, 0.0],
                                          "quadratic_n_per_mps2": [0.03, 0.04, 0.06] if drag else [0.0] * 3})
    return v.model_copy(update={"rotor": rotor, "body_drag": body, "battery": None})


def rotorpy_params(v, drag, lag):
    pos = v.rotor_positions_m() @ DF  # rows: FRD -> FLU (DF is symmetric)
    J = DF @ v.inertia.matrix() @ DF
    return {
        "mass": v.mass_kg, "Ixx": J[0, 0], "Iyy": J[1, 1], "Izz": J[2, 2],
        "Ixy": J[0, 1], "Ixz": J[0, 2], "Iyz": J[1, 2],
        "num_rotors": len(v.rotors),
        "rotor_pos": {f"r{i + 1}": pos[i] for i in range(len(v.rotors))},
        "rotor_directions": -v.spin_signs(),
        "c_Dx": v.body_drag.quadratic_n_per_mps2[0], "c_Dy": v.body_drag.quadratic_n_per_mps2[1],
        "c_Dz": v.body_drag.quadratic_n_per_mps2[2],
        "k_eta": v.rotor.thrust_coefficient_n_per_radps2, "k_m": v.rotor.torque_coefficient_nm_per_radps2,
        "k_d": v.rotor.drag_coefficient_n_per_radps_mps, "k_z": v.rotor.axial_drag_coefficient_n_per_radps_mps,
        "k_h": 0.0, "k_flap": 0.0,
        "tau_m": 0.03 if lag else 1.0,
        "rotor_speed_min": v.rotor.speed_min_radps, "rotor_speed_max": v.rotor.speed_max_radps,
        "motor_noise_std": 0.0,
    }


def make_rotorpy(v, drag, lag):
    p = rotorpy_params(v, drag, lag)
    n = p["num_rotors"]
    if n == 4:
        return rotorpy_mr.Multirotor(p, control_abstraction="cmd_motor_speeds", aero=drag, enable_ground=False,
                                     integrator_kwargs={"method": "DOP853", "rtol": 1e-10, "atol": 1e-10})
    # construct as a quad (its 4 x n allocation inverse), then give it the real rotor set
    p4 = dict(p, num_rotors=4, rotor_pos={k: p["rotor_pos"][k] for k in list(p["rotor_pos"])[:4]},
              rotor_directions=np.array([1.0, -1.0, 1.0, -1.0]))
    mr = MultirotorN(p4, control_abstraction="cmd_motor_speeds", aero=drag, enable_ground=False,
                     integrator_kwargs={"method": "DOP853", "rtol": 1e-10, "atol": 1e-10})
    mr.num_rotors = n
    mr.rotor_pos = p["rotor_pos"]
    mr.rotor_dir = p["rotor_directions"]
    mr.extract_geometry()
    return mr


def speed_sequence(plant, rng):
    """Hover speeds plus a seeded random perturbation per step: independent +-1 % jumps on top of
    slow per-rotor sines of 0.5 %, so the vehicle tilts, turns and drifts by metres in 5 s (open
    loop: larger perturbations tumble it)."""
    n_steps = int(round(T_END / DT))
    wh = plant.hover_speeds()
    t = np.arange(n_steps) * DT
    ph = rng.uniform(0, 2 * np.pi, wh.size)
    fr = rng.uniform(0.3, 0.8, wh.size)
    slow = 0.005 * np.sin(2 * np.pi * fr[None, :] * t[:, None] + ph[None, :])
    return wh * (1.0 + slow + rng.uniform(-0.01, 0.01, (n_steps, wh.size)))


def fly_both(name, drag, lag, seed=3, flip_spin=False):
    """Max position error [m], max attitude error [deg], max distance travelled [m] and max tilt
    [deg] over 5 s. ``flip_spin`` gives our plant the wrong spin directions (rotorpy keeps the
    right ones): the comparison must then fail."""
    v = vehicle(name, drag, lag)
    rp_vehicle = v
    if flip_spin:
        v = v.model_copy(update={"rotors": [r.model_copy(update={"spin": "cw" if r.spin == "ccw" else "ccw"})
                                            for r in v.rotors]})
    preset = PlantPreset(name="cmp", vehicle=name, substeps=4,
                         wind=WindConfig(mean_ned_mps=list(WIND_NED) if drag else [0.0, 0.0, 0.0]))
    ours = RotorPlant(PlantSetup(preset, v, None, None), seed=seed)
    rng = np.random.default_rng(seed)
    seq = speed_sequence(ours, rng)
    p0, v0 = np.array([0.0, 0.0, -50.0]), np.array([1.0, -0.5, 0.2])
    eul0, w0 = (0.05, -0.08, 0.6), np.array([0.03, -0.02, 0.2])
    ours.set_state(position_ned=p0, velocity_ned=v0, euler=eul0, rates_frd=w0, rotor_speeds=seq[0])
    R0 = Rotation.from_quat(np.roll(ours.quaternion, -1)).as_matrix()
    wind = M @ WIND_NED if drag else np.zeros(3)
    st = {"x": M @ p0, "v": M @ v0, "q": Rotation.from_matrix(M @ R0 @ DF).as_quat(), "w": DF @ w0,
          "wind": wind, "rotor_speeds": seq[0].copy()}
    mr = make_rotorpy(rp_vehicle, drag, lag)
    pos_err, att_err, travel, tilt = [], [], 0.0, 0.0
    for k in range(len(seq)):
        if not lag:
            st["rotor_speeds"] = seq[k].copy()
        st = mr.step(st, {"cmd_motor_speeds": seq[k]}, DT)
        st["wind"] = wind
        ours.step_speeds(seq[k], DT)
        R_ours = Rotation.from_quat(np.roll(ours.quaternion, -1)).as_matrix()
        R_rp = M.T @ Rotation.from_quat(st["q"]).as_matrix() @ DF  # back to NED/FRD
        pos_err.append(np.linalg.norm(M.T @ st["x"] - ours.position_ned))
        att_err.append(np.degrees(Rotation.from_matrix(R_ours.T @ R_rp).magnitude()))
        travel = max(travel, np.linalg.norm(ours.position_ned - p0))
        tilt = max(tilt, np.degrees(np.arccos(np.clip(R_ours[2, 2], -1, 1))))
    return max(pos_err), max(att_err), travel, tilt


CASES = [(name, drag, lag) for name in ("quad_x", "hexa_x") for drag in (False, True) for lag in (False, True)]


@pytest.mark.parametrize("name,drag,lag", CASES)
def test_matches_rotorpy(name, drag, lag):
    pos, att, travel, tilt = fly_both(name, drag, lag)
    print(f"{name} drag={drag} lag={lag}: max |dp| {pos:.2e} m, max attitude error {att:.2e} deg, "
          f"travel {travel:.2f} m, max tilt {tilt:.1f} deg")
    assert travel > 2.0 and tilt > 5.0, "the manoeuvre must actually move the vehicle"
    assert pos < 0.01
    assert att < 0.5


def test_comparison_detects_a_wrong_convention():
    """The same flight with our spin directions flipped (a wrong yaw-moment mapping) fails."""
    pos, att, _, _ = fly_both("quad_x", False, True, flip_spin=True)
    assert pos > 0.05 or att > 5.0
