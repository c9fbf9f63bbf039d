"""The Gymnasium environment: registration, checker, MDP, bad input, shared observation."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from flightsim import constants as C
from flightsim.model import state_at
from policy.observation import OBSERVATION_LAYOUT, OBSERVATION_SIZE
from training.env import START_ANGLE_VALUES, ArDroneGoToTargetEnv


def test_registered_and_passes_checker():
    env = gym.make("training:ArDroneGoToTarget-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (22,)
    assert env.action_space.shape == (4,)


def test_observation_layout_pinned():
    assert OBSERVATION_SIZE == 22
    assert OBSERVATION_LAYOUT["relative_position_ned"] == slice(0, 3)
    assert OBSERVATION_LAYOUT["previous_action"] == slice(18, 22)
    env = ArDroneGoToTargetEnv()
    st = state_at((1.0, 2.0, -3.0), euler=(0.1, 0.2, 0.3), velocity_ned=(0.4, 0.5, 0.6), body_rates=(0.7, 0.8, 0.9))
    obs, _ = env.reset(options={"start_state": st, "target_ned": (0.5, 0.5, -1.0)})
    assert np.allclose(obs[0:3], [0.5, 1.5, -2.0], atol=1e-6)
    # body(FRD) -> world(NED) = Rz(yaw) Ry(pitch) Rx(roll), written out here, not taken from the model
    roll, pitch, yaw = 0.1, 0.2, 0.3
    rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    assert np.allclose(obs[3:12], (rz @ ry @ rx).ravel(), atol=1e-6)
    assert np.allclose(obs[12:15], [0.7, 0.8, 0.9], atol=1e-6)
    assert np.allclose(obs[15:18], [0.4, 0.5, 0.6], atol=1e-6)
    assert np.allclose(obs[18:22], 0)


def test_the_history_layout_holds_the_actions_sent_before_the_previous_one_most_recent_first():
    """'history' (issue #23): the general 30 values, then the actions of steps t-2 ... t-5; zeros
    at the start, shifted one step per control step, in the env and in the builder alike."""
    from policy.observation import HISTORY_STEPS, ObservationBuilder

    assert HISTORY_STEPS == 4 and OBSERVATION_LAYOUT["action_history"] == slice(30, 46)
    env = ArDroneGoToTargetEnv(observation="history")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (46,) and np.all(obs[18:22] == 0) and np.all(obs[30:46] == 0)
    sent = [np.full(4, v, dtype=np.float32) for v in (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)]
    for k, a in enumerate(sent):
        obs, *_ = env.step(a)
        assert np.allclose(obs[18:22], a)  # the previous action
        earlier = [sent[k - 1 - j] if k - 1 - j >= 0 else np.zeros(4) for j in range(HISTORY_STEPS)]
        assert np.allclose(obs[30:46], np.concatenate(earlier)), k
    # a handover: the actions the vehicle flew replace those the builder applied, oldest first
    b = ObservationBuilder("history")
    for a in sent:
        b.observe((0, 0, 0), (0, 0, 0), np.eye(3), (0, 0, 0), (0, 0, 0))
        b.applied(a)
    flown = [np.full(4, -0.7, dtype=np.float32), np.full(4, -0.8, dtype=np.float32)]
    b.take_over(flown)
    obs = b.observe((0, 0, 0), (0, 0, 0), np.eye(3), (0, 0, 0), (0, 0, 0))
    assert np.allclose(obs[18:22], -0.8) and np.allclose(obs[30:34], -0.7)
    assert np.allclose(obs[34:46], np.concatenate([sent[3], sent[2], sent[1]]))
    assert np.all(obs[27:30] == 0)  # the integral restarts with the new controller


def test_the_action_change_term_costs_its_weight_per_squared_change_of_the_action_sent():
    envs = [ArDroneGoToTargetEnv(reward_fn="general", reward_weights={"action_change": w}) for w in (0.0, 0.5)]
    for e in envs:
        e.reset(seed=3)
    prev = np.zeros(4)
    for a in ([0.1, -0.2, 0.3, 0.0], [0.1, -0.2, 0.3, 0.0], [-0.4, 0.2, 0.0, 0.1]):
        a = np.array(a, dtype=np.float32)
        r0, r1 = (e.step(a)[1] for e in envs)
        assert r0 - r1 == pytest.approx(0.5 * float(((a.astype(float) - prev) ** 2).sum()), abs=1e-7)
        prev = a


def test_action_maps_affinely_to_pwm():
    assert np.allclose(C.action_to_pwm(np.array([-1, 0, 0.5, 1])), [0, 50, 75, 100])
    env = ArDroneGoToTargetEnv()
    env.reset(seed=0)
    obs, *_ = env.step(np.array([-1, 0, 0.5, 1], dtype=np.float32))
    assert np.allclose(env.model.motor_pwm, [0, 50, 75, 100])
    assert np.allclose(obs[18:22], [-1, 0, 0.5, 1])


def test_reward_and_eval_return():
    env = ArDroneGoToTargetEnv()
    st = state_at((0.0, 0.0, -1.7 + 0.5))
    env.reset(options={"start_state": st})
    hover = C.pwm_to_action(np.full(4, C.HOVER_PWM)).astype(np.float32)
    _, r, term, trunc, info = env.step(hover)
    d = info["distance_m"]
    assert d == pytest.approx(0.5, abs=0.01)
    p, q, rr = env.model.raw_state()[9:12]
    assert r == pytest.approx(1.5 - d - 0.05 * abs(p) - 0.05 * abs(q) - 0.1 * abs(rr))
    assert info["eval_return"] == pytest.approx(4.0 - 1.25 * d)


def test_termination_beyond_6_5_m_and_truncation_at_250():
    env = ArDroneGoToTargetEnv()
    env.reset(options={"start_state": state_at((0, 0, -1.7 - 6.4), velocity_ned=(0, 0, -3.0))})
    _, _, term, trunc, info = env.step(np.zeros(4, dtype=np.float32))
    assert term and not trunc and info["distance_m"] > 6.5
    env.reset(options={"start_state": state_at((0, 0, -1.7))})
    hover = C.pwm_to_action(np.full(4, C.HOVER_PWM)).astype(np.float32)
    for k in range(250):
        _, _, term, trunc, _ = env.step(hover)
        assert not term
        if k < 249:
            assert not trunc
    assert trunc


def test_ground_strike_in_flight_is_a_crash_but_takeoff_is_allowed():
    env = ArDroneGoToTargetEnv()
    env.reset(options={"start_state": state_at((0, 0, -0.5), velocity_ned=(0, 0, 2.0))})
    for _ in range(20):
        _, _, term, _, info = env.step(-np.ones(4, dtype=np.float32))
        if term:
            break
    assert term and info["crashed"]
    env.reset(options={"start_state": state_at((0, 0, -0.043), motor_pwm=np.zeros(4))})
    for _ in range(30):
        _, _, term, _, info = env.step(np.full(4, 0.3, dtype=np.float32))
        assert not term
    assert env.model.raw_state()[2] < -0.3


def test_start_distribution_is_the_papers():
    env = ArDroneGoToTargetEnv()
    xs, zs, angles = set(), set(), set()
    from flightsim.model import quaternion_to_euler

    for seed in range(300):
        env.reset(seed=seed)
        s = env.model.raw_state()
        xs.add(round(s[0], 6))
        zs.add(round(-s[2], 6))
        q = env.model.state().quaternion_wxyz
        angles.update(round(a, 6) for a in quaternion_to_euler(q))
        assert np.allclose(s[3:6], 0) and np.allclose(s[9:12], 0)
    assert xs == {-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5}
    assert zs <= {round(1.2 + 0.1 * k, 6) for k in range(11)} and len(zs) == 11
    assert angles == {round(a, 6) for a in START_ANGLE_VALUES}  # every listed angle is drawn, nothing else


def test_paper_start_draws_what_rng_choice_drew():
    """sample_paper_start draws its six indices in one rng.integers call (cheap); the starts and the
    generator's stream must stay those of the rng.choice draws the policies were trained on."""
    from training.env import START_XY_VALUES, START_Z_UP_VALUES, sample_paper_start, start_state_zup

    for seed in range(50):
        fast, ref = np.random.default_rng(seed), np.random.default_rng(seed)
        for k in range(40):
            if k % 3 == 0:  # an odd 32-bit draw before: the buffered half-word must carry over alike
                fast.random(), ref.random()
            got = sample_paper_start(fast)
            x, y = ref.choice(START_XY_VALUES, size=2)
            z = ref.choice(START_Z_UP_VALUES)
            want = start_state_zup((x, y, z), ref.choice(START_ANGLE_VALUES, size=3))
            for f in ("position_ned_m", "quaternion_wxyz", "motor_pwm"):
                assert getattr(got, f).tobytes() == getattr(want, f).tobytes()
        assert fast.bit_generator.state == ref.bit_generator.state


def test_seed_reproduces():
    a, b = ArDroneGoToTargetEnv(), ArDroneGoToTargetEnv()
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    assert np.array_equal(oa, ob)
    acts = np.random.default_rng(0).uniform(-1, 1, (30, 4)).astype(np.float32)
    for act in acts:
        ra = a.step(act)
        rb = b.step(act)
        assert np.array_equal(ra[0], rb[0]) and ra[1] == rb[1]


def test_moving_target_option():
    env = ArDroneGoToTargetEnv()
    path = np.stack([np.linspace(0, 1, 11), np.zeros(11), np.full(11, -1.7)], axis=1)
    env.reset(options={"start_state": state_at((0, 0, -1.7)), "target_path_ned": path})
    hover = C.pwm_to_action(np.full(4, C.HOVER_PWM)).astype(np.float32)
    for k in range(10):
        obs, _, term, trunc, _ = env.step(hover)
        assert np.allclose(env.target_ned, path[k + 1])
    assert trunc and obs[0] == pytest.approx(-1.0, abs=1e-3)


def test_bad_input_is_refused_clearly():
    env = ArDroneGoToTargetEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0, np.nan, 0, 0], dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, dtype=np.float32))
    with pytest.raises(ValueError, match="unknown model option"):
        env.reset(options={"model_options": {"gravity": 2}})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"start": 1})
    with pytest.raises(ValueError, match="below the ground"):
        env.reset(options={"start_state": state_at((0, 0, 1.0))})
    with pytest.raises(ValueError, match="target"):
        env.reset(options={"target_ned": (0, np.nan, -1)})
    # out-of-range actions are clipped (documented)
    env.reset(seed=0)
    obs, *_ = env.step(np.array([5, -5, 0, 0], dtype=np.float32))
    assert np.allclose(obs[18:22], [1, -1, 0, 0]) and np.isfinite(obs).all()


def test_random_actions_never_produce_nonfinite_states():
    env = ArDroneGoToTargetEnv()
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    # the most angular acceleration the motors can give (full differential thrust; reaction torque)
    dt = C.thrust_newtons(C.PWM_MAX) - C.thrust_newtons(C.PWM_MIN)
    alpha_max = np.array([2 * dt * C.ROTOR_OFFSET_M / C.INERTIA_KGM2[0], 2 * dt * C.ROTOR_OFFSET_M / C.INERTIA_KGM2[1],
                          4 * C.REACTION_TORQUE_NM_PER_PWM * C.PWM_MAX / C.INERTIA_KGM2[2]])
    steps = 0
    for _ in range(3000):
        obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        steps += 1
        assert np.isfinite(obs).all() and np.isfinite(r)
        # from rest, no faster than the motors alone could spin it: ground contact adds no energy
        assert np.all(np.abs(obs[12:15]) <= alpha_max * steps * C.CONTROL_DT_S + 1.0), (steps, obs[12:15])
        if term or trunc:
            env.reset()
            steps = 0


def test_reward_weights_default_to_the_shipped_rewards_float_for_float_and_each_takes_effect():
    from training.rewards import RewardWeights, general_reward, paper_reward, precision_reward

    rng = np.random.default_rng(3)
    for d, p, q, r in rng.uniform(-2, 2, (200, 4)):
        d = abs(d)
        # the formulas the shipped policies were trained with, written out: equal, not approximately
        assert paper_reward(d, p, q, r) == 1.5 - d - 0.05 * abs(p) - 0.05 * abs(q) - 0.1 * abs(r)
        assert precision_reward(d, p, q, r) == paper_reward(d, p, q, r) + 0.5 * math.exp(-((d / 0.1) ** 2))
        assert general_reward(d, p, q, r) == (2.5 - min(d, 1.5) - min(0.05 * abs(p) + 0.05 * abs(q) + 0.1 * abs(r), 0.4)
                                              + 0.5 * math.exp(-((d / 0.1) ** 2)))
    d, p, q, r = 0.3, 0.2, -0.4, 0.6
    assert paper_reward(d, p, q, r, RewardWeights(distance=2.0)) == pytest.approx(paper_reward(d, p, q, r) - d)
    assert paper_reward(d, p, q, r, RewardWeights(rates=0.0)) == pytest.approx(1.5 - d)
    assert precision_reward(0.0, 0, 0, 0, RewardWeights(precision_bonus=1.0)) == pytest.approx(2.5)
    wide = precision_reward(0.1, 0, 0, 0, RewardWeights(precision_scale_m=0.2))
    assert wide == pytest.approx(1.4 + 0.5 * math.exp(-0.25))
    for bad in ({"distance": -1.0}, {"rates": float("nan")}, {"precision_scale_m": 0.0}, {"distance_cap_m": 1.0}):
        with pytest.raises(ValueError, match="reward weight"):
            RewardWeights(**bad)
    # the cap: beyond 1.5 m the default pays nothing for a metre closer; a cap of 4 m pays for
    # each metre up to 4, and a step alive still pays where it did (rates and bonus at 0 here)
    flat = RewardWeights(rates=0.0, precision_bonus=0.0)
    far = RewardWeights(rates=0.0, precision_bonus=0.0, distance_cap_m=4.0)
    assert general_reward(2.2, 0, 0, 0, flat) == general_reward(1.6, 0, 0, 0, flat) == 1.0
    assert general_reward(1.6, 0, 0, 0, far) - general_reward(2.2, 0, 0, 0, far) == pytest.approx(0.6)
    assert general_reward(1.0, 0, 0, 0, far) - general_reward(1.0, 0, 0, 0, flat) == pytest.approx(2.5)
    assert general_reward(5.0, 0, 0, 0, far) == pytest.approx(1.0)


def test_the_env_flies_the_reward_weights_it_is_given():
    st = state_at((0.0, 0.0, -1.7 + 0.5))
    hover = C.pwm_to_action(np.full(4, C.HOVER_PWM)).astype(np.float32)
    rewards = []
    for weights in (None, {"distance": 3.0}):
        env = ArDroneGoToTargetEnv(reward_weights=weights)
        env.reset(options={"start_state": st})
        _, r, *_, info = env.step(hover)
        rewards.append((r, info["distance_m"]))
    (r1, d1), (r3, d3) = rewards
    assert d1 == pytest.approx(d3) and r3 == pytest.approx(r1 - 2.0 * d1)
