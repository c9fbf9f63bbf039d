"""Physics of the JSBSim AR.Drone model: hover, free fall, torque signs, ground, reproducibility."""

import numpy as np
import pytest

from flightsim import constants as C
from flightsim.model import ArDroneModel, ModelOptions, state_at


@pytest.fixture(scope="module")
def model():
    return ArDroneModel()


def test_physics_step_is_paper_fine(model):
    assert model.physics_dt_s <= 1 / 200 + 1e-12
    assert model.substeps * model.physics_dt_s == pytest.approx(C.CONTROL_DT_S)


def test_hover_pwm_holds_altitude_for_5s(model):
    assert C.HOVER_PWM == pytest.approx(50.2, abs=0.1)
    model.reset(state_at((0.3, -0.2, -2.0)))
    for _ in range(100):
        s = model.step(np.full(4, C.HOVER_PWM))
    assert s.time_s == pytest.approx(5.0)
    assert np.abs(s.position_ned_m - [0.3, -0.2, -2.0]).max() < 0.01
    assert np.abs(s.euler_rad).max() < 1e-6


def test_free_fall_accelerates_at_g(model):
    model.reset(state_at((0, 0, -80.0)))
    s0 = model.step(np.zeros(4), stopped=True)
    for _ in range(10):
        s1 = model.step(np.zeros(4), stopped=True)
    accel = (s1.velocity_ned_mps[2] - s0.velocity_ned_mps[2]) / (10 * C.CONTROL_DT_S)
    assert accel == pytest.approx(C.GRAVITY_MPS2, rel=1e-3)


def test_pwm_zero_still_gives_paper_idle_thrust(model):
    # Tr(0) = 0.139 N per rotor: with PWM 0 the drone falls slower than g
    model.reset(state_at((0, 0, -80.0)))
    s0 = model.step(np.zeros(4))
    for _ in range(10):
        s1 = model.step(np.zeros(4))
    accel = (s1.velocity_ned_mps[2] - s0.velocity_ned_mps[2]) / (10 * C.CONTROL_DT_S)
    expected = C.GRAVITY_MPS2 - 4 * C.thrust_newtons(0.0) / C.MASS_KG
    assert accel == pytest.approx(expected, rel=2e-3)


def _rates_after(model, delta):
    model.reset(state_at((0, 0, -3.0)))
    pwm = np.full(4, C.HOVER_PWM) + np.asarray(delta)
    return model.step(pwm).body_rates_radps


def test_motor_order_and_numbering_are_pinned():
    assert C.MOTOR_NAMES == ("front_right", "front_left", "rear_left", "rear_right")
    pos = C.MOTOR_POSITIONS_FRD_M
    assert pos[0, 0] > 0 and pos[0, 1] > 0  # front-right: x forward, y right
    assert pos[1, 0] > 0 and pos[1, 1] < 0
    assert pos[2, 0] < 0 and pos[2, 1] < 0
    assert pos[3, 0] < 0 and pos[3, 1] > 0
    assert C.MOTOR_SPIN_CCW_FROM_ABOVE == (True, False, True, False)
    assert np.allclose(np.hypot(pos[:, 0], pos[:, 1]), 0.1763, atol=1e-4)


def test_right_side_thrust_rolls_left(model):
    p, q, r = _rates_after(model, [1, 0, 0, 1])  # front-right, rear-right
    assert p < -0.01 and abs(q) < 1e-9 and abs(r) < 1e-9


def test_front_thrust_pitches_up(model):
    p, q, r = _rates_after(model, [1, 1, 0, 0])
    assert q > 0.01 and abs(p) < 1e-9


def test_reaction_torque_yaw_sign_and_magnitude(model):
    # more on the CCW rotors (0, 2): body is pushed clockwise seen from above -> +r (FRD)
    dp = 5.0
    p, q, r = _rates_after(model, [dp, -dp, dp, -dp])
    torque = C.REACTION_TORQUE_NM_PER_PWM * 4 * dp
    # the command acts from the second of the 10 sub-steps (JSBSim integrates first)
    expected = torque / C.INERTIA_KGM2[2] * C.CONTROL_DT_S * 9 / 10
    assert r > 0
    assert r == pytest.approx(expected, rel=0.05)
    assert abs(p) < 1e-9 and abs(q) < 1e-9


def test_roll_rate_magnitude_matches_inertia(model):
    dp = 1.0
    p, _, _ = _rates_after(model, [dp, 0, 0, dp])
    dT = C.thrust_newtons(C.HOVER_PWM + dp) - C.thrust_newtons(C.HOVER_PWM)
    expected = -2 * dT * C.ROTOR_OFFSET_M / C.INERTIA_KGM2[0] * C.CONTROL_DT_S * 9 / 10
    assert p == pytest.approx(expected, rel=0.05)


def test_rests_on_ground_without_sinking_or_jitter(model):
    model.reset(state_at((0, 0, -0.045), motor_pwm=np.zeros(4)))
    zs = []
    for _ in range(60):
        s = model.step(np.zeros(4), stopped=True)
        zs.append(s.position_ned_m[2])
    zs = np.array(zs[20:])
    assert s.on_ground
    assert np.ptp(zs) < 1e-4  # no jitter
    assert -0.05 < zs.mean() < -0.03  # legs 5 cm below the CG, a few mm of compression
    assert np.abs(s.velocity_ned_mps).max() < 1e-3


def test_takes_off_from_the_ground(model):
    model.reset(state_at((0, 0, -0.043), motor_pwm=np.zeros(4)))
    for _ in range(20):
        s = model.step(np.full(4, 60.0))
    assert s.position_ned_m[2] < -0.3
    assert not s.on_ground


def test_same_inputs_reproduce_bit_identically():
    rng = np.random.default_rng(3)
    cmds = rng.uniform(30, 70, (60, 4))
    a, b = ArDroneModel(), ArDroneModel()
    start = state_at((0.1, 0.2, -2.0), euler=(0.2, -0.1, 0.3), body_rates=(0.1, 0, 0))
    runs = []
    for m in (a, b, a):
        m.reset(start)
        runs.append(np.array([m.step(c).position_ned_m for c in cmds]))
        m.reset(state_at((1, 1, -1)))  # perturb history
        m.step(np.full(4, 80.0))
    assert np.array_equal(runs[0], runs[1]) and np.array_equal(runs[0], runs[2])


def test_zup_target_converts_once():
    assert np.array_equal(C.zup_to_ned((0, 0, 1.7)), [0, -0.0, -1.7])
    from training.env import PAPER_TARGET_NED

    assert tuple(PAPER_TARGET_NED) == (0.0, 0.0, -1.7)


def test_reset_to_full_state(model):
    st = state_at((1.0, -2.0, -3.0), euler=(0.3, -0.2, 1.0), velocity_ned=(0.5, -0.4, 0.2),
                  body_rates=(0.1, -0.2, 0.3), motor_pwm=[10, 20, 30, 40])
    s = model.reset(st)
    assert np.allclose(s.position_ned_m, st.position_ned_m, atol=1e-9)
    assert np.allclose(s.velocity_ned_mps, st.velocity_ned_mps, atol=1e-9)
    assert np.allclose(s.euler_rad, [0.3, -0.2, 1.0], atol=1e-9)
    assert np.allclose(s.body_rates_radps, st.body_rates_radps, atol=1e-9)
    assert np.allclose(s.motor_pwm, [10, 20, 30, 40])
    assert np.allclose(s.rotation_matrix @ s.rotation_matrix.T, np.eye(3), atol=1e-12)


def test_options_applied_again_fly_as_when_first_applied():
    """A reset with the options object applied last rewrites only what a JSBSim reset zeroes (drag,
    external force): it must fly bit for bit as a reset with an equal, new object."""
    opts = {"mass_scale": 1.15, "inertia_scale": (1.1, 1.0, 0.95), "thrust_scale": (0.9, 1.0, 0.95, 1.0),
            "motor_time_constant_s": 0.03, "linear_drag_n_per_mps": 0.2, "external_force_ned_n": (0.2, -0.1, 0.05)}
    shared = ModelOptions.from_dict(opts)
    cmds = np.random.default_rng(4).uniform(40, 60, (30, 4))
    start = state_at((0.3, -0.2, -2.0), euler=(0.1, -0.2, 0.4), velocity_ned=(0.5, 0, -0.2))
    reused, fresh = ArDroneModel(), ArDroneModel()
    runs = {id(reused): [], id(fresh): []}
    for _ in range(3):
        for m, o in ((reused, shared), (fresh, ModelOptions.from_dict(opts))):
            m.reset(start, o)
            m.set_external_force((1.0, 1.0, 0.0))  # a gust mid-episode: the next reset restores the options'
            runs[id(m)].append(np.array([m.step(c).position_ned_m for c in cmds]))
    for a, b in zip(runs[id(reused)], runs[id(fresh)], strict=True):
        assert a.tobytes() == b.tobytes()
    assert runs[id(reused)][0].tobytes() == runs[id(reused)][2].tobytes()


def test_model_options_change_the_physics(model):
    def climb(opts):
        model.reset(state_at((0, 0, -2.0)), opts)
        for _ in range(20):
            s = model.step(np.full(4, C.HOVER_PWM))
        return s

    assert abs(climb(None).position_ned_m[2] + 2.0) < 1e-3
    assert climb({"mass_scale": 1.2}).position_ned_m[2] > -1.9  # heavier sinks
    assert climb({"thrust_scale": (1.1, 1.1, 1.1, 1.1)}).position_ned_m[2] < -2.1
    assert climb({"external_force_ned_n": (1.0, 0, 0)}).position_ned_m[0] > 0.1
    # the identification's four fits differ: at hover PWM the left and front pairs push harder or
    # softer, and the drone rolls and pitches the way that imbalance says (FRD: left thrust rolls
    # right-wing-down, front thrust pitches nose up)
    t = [C.thrust_newtons(C.HOVER_PWM, fit) for fit in C.PER_MOTOR_THRUST_FITS]
    fr, fl, rl, rr = t
    model.reset(state_at((0, 0, -2.0)), {"thrust_fits": C.PER_MOTOR_THRUST_FITS})
    rates = model.step(np.full(4, C.HOVER_PWM)).body_rates_radps  # one step: the torque's first effect
    assert np.sign(rates[0]) == np.sign((fl + rl) - (fr + rr)) and abs(rates[0]) > 1e-2
    assert np.sign(rates[1]) == np.sign((fr + fl) - (rl + rr)) and abs(rates[1]) > 1e-2
    # drag slows a moving drone
    model.reset(state_at((0, 0, -2), velocity_ned=(2, 0, 0)), {"linear_drag_n_per_mps": 0.2})
    for _ in range(20):
        s = model.step(np.full(4, C.HOVER_PWM))
    assert s.velocity_ned_mps[0] < 2 * np.exp(-0.2 / C.MASS_KG * 1.0) * 1.05
    # motor lag: effective PWM approaches the command
    model.reset(state_at((0, 0, -2), motor_pwm=[50] * 4), {"motor_time_constant_s": 0.05})
    s = model.step(np.full(4, 60.0))
    assert 55 < s.motor_pwm[0] < 60
    # inertia scale slows the roll response
    model.reset(state_at((0, 0, -3.0)), {"inertia_scale": (2.0, 1.0, 1.0)})
    p2 = model.step(np.full(4, C.HOVER_PWM) + [1, 0, 0, 1]).body_rates_radps[0]
    model.reset(state_at((0, 0, -3.0)))
    p1 = model.step(np.full(4, C.HOVER_PWM) + [1, 0, 0, 1]).body_rates_radps[0]
    assert p2 == pytest.approx(p1 / 2, rel=0.02)


def test_bad_inputs_are_refused(model):
    model.reset(state_at())
    with pytest.raises(ValueError, match="NaN"):
        model.step([50, np.nan, 50, 50])
    with pytest.raises(ValueError, match="4 PWM"):
        model.step([50, 50])
    with pytest.raises(ValueError, match="unknown model option"):
        model.reset(state_at(), {"wind": 3})
    with pytest.raises(ValueError, match="below the ground"):
        model.reset(state_at((0, 0, 0.5)))
    with pytest.raises(ValueError, match="finite"):
        model.reset(state_at((np.inf, 0, -1)))
    with pytest.raises(ValueError, match="quaternion"):
        bad = state_at()
        bad.quaternion_wxyz = np.array([2.0, 0, 0, 0])
        model.reset(bad)
    with pytest.raises(ValueError, match="mass_scale"):
        ModelOptions.from_dict({"mass_scale": -1})
    # out-of-range PWM is clipped (documented), never NaN
    model.reset(state_at())
    s = model.step([150, -20, 50, 50])
    assert np.isfinite(s.position_ned_m).all()
    assert s.motor_pwm.tolist() == [100.0, 0.0, 50.0, 50.0]


def test_frame_conventions_agree():
    """Euler (ZYX), quaternion (w, x, y, z) and body->NED matrix: one definition, consistent."""
    from flightsim import frames

    rng = np.random.default_rng(0)
    for _ in range(50):
        e = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        q = frames.euler_to_quaternion(*e)
        assert np.allclose(frames.quaternion_to_euler(q), e, atol=1e-9)
        assert np.allclose(frames.rotation_rows_from_quaternion(q), frames.rotation_rows_from_euler(*e), atol=1e-12)
    # nose up (positive pitch) sends the body x axis up, i.e. to negative NED z
    r = np.array(frames.rotation_rows_from_euler(0.0, 0.3, 0.0)).reshape(3, 3)
    assert r[2, 0] < 0
    # positive yaw turns the nose from north to east
    r = np.array(frames.rotation_rows_from_euler(0.0, 0.0, 0.5)).reshape(3, 3)
    assert r[1, 0] > 0


def test_the_onboard_prediction_agrees_with_jsbsim_over_one_control_step(model):
    """flightsim.rigid_body.predict (the companion's plan) is the JSBSim aircraft's physics:
    20 random airborne states and commands, one 50 ms step each."""
    from flightsim.frames import quaternion_to_euler
    from flightsim.rigid_body import predict

    rng = np.random.default_rng(0)
    worst = np.zeros(4)
    for _ in range(20):
        pwm = rng.uniform(25, 80, 4)
        s = state_at((0.3, -0.2, -1.5), euler=rng.uniform(-0.6, 0.6, 3), velocity_ned=rng.uniform(-1, 1, 3),
                     body_rates=rng.uniform(-1.5, 1.5, 3), motor_pwm=pwm)
        model.reset(s)
        model.step_unchecked(list(pwm))
        raw = np.asarray(model.raw_state())
        pos, vel, quat, rates = predict(s.position_ned_m, s.velocity_ned_mps, s.quaternion_wxyz, s.body_rates_radps,
                                        pwm)
        euler_err = (np.subtract(quaternion_to_euler(quat), raw[6:9]) + np.pi) % (2 * np.pi) - np.pi
        err = [np.abs(np.subtract(pos, raw[0:3])).max(), np.abs(np.subtract(vel, raw[3:6])).max(),
               np.abs(euler_err).max(), np.abs(np.subtract(rates, raw[9:12])).max()]
        worst = np.maximum(worst, err)
    # position, velocity, attitude, rates: against a step that moves them by up to ~5 cm, ~0.5 m/s,
    # ~0.1 rad and ~3 rad/s
    assert worst[0] < 1e-3 and worst[1] < 1e-2 and worst[2] < 1e-2 and worst[3] < 1e-2, worst
    moved = predict((0, 0, -1.5), (0, 0, 0), (1, 0, 0, 0), (0, 0, 0), [C.HOVER_PWM + 10, C.HOVER_PWM] * 2)
    assert moved[3][2] == pytest.approx(0.02 / C.INERTIA_KGM2[2] * 0.05, rel=0.01)  # the CCW pair yaws it +


def test_euler_from_rotation_rows_inverts_rotation_rows_from_euler():
    from flightsim.frames import euler_from_rotation_rows, rotation_rows_from_euler

    rng = np.random.default_rng(0)
    for roll, pitch, yaw in zip(rng.uniform(-3.1, 3.1, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(-3.1, 3.1, 50),
                                strict=True):
        back = euler_from_rotation_rows(rotation_rows_from_euler(roll, pitch, yaw))
        assert np.allclose(back, (roll, pitch, yaw), atol=1e-9)
