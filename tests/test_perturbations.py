"""The environment's options beyond the paper: each does what it says, and nothing when off."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from flightsim.model import state_at
from policy.actor import NumpyActor
from policy.observation import INTEGRAL_DECAY, INTEGRAL_LIMIT_M_S, OBSERVATION_LAYOUT, ObservationBuilder
from training.env import PAPER_TARGET_NED, ArDroneGoToTargetEnv
from training.perturbations import DR_PRESETS, DomainRandomization, Perturbations

START = state_at((0.5, -0.3, -1.4), euler=(0.1, -0.1, 0.4))


def rollout(env, actions, options=None):
    env.reset(seed=0, options={"start_state": START, **(options or {})})
    states, obs, infos = [], [], []
    for a in actions:
        o, _, _, _, info = env.step(np.asarray(a, dtype=np.float32))
        states.append(np.array(env.model.raw_state()))
        obs.append(o)
        infos.append(info)
    return np.array(states), np.array(obs), infos


ACTIONS = [np.full(4, 0.05 * math.sin(k / 3)) + np.array([0.02, -0.02, 0.02, -0.02]) * (k % 5) for k in range(40)]


def test_action_delay_flies_each_action_that_many_steps_later():
    env = ArDroneGoToTargetEnv()
    delayed, _, _ = rollout(env, ACTIONS, {"perturbations": {"action_delay_steps": 2}})
    shifted, _, _ = rollout(env, [np.zeros(4), np.zeros(4), *ACTIONS[:-2]])
    assert np.allclose(delayed, shifted, atol=1e-12)
    nominal, _, _ = rollout(env, ACTIONS)
    assert not np.allclose(delayed, nominal, atol=1e-4)


def test_command_loss_holds_the_last_command_flown_and_the_controller_does_not_see_it():
    env = ArDroneGoToTargetEnv()
    flown = []
    step = env.model.step_unchecked
    env.model.step_unchecked = lambda pwm, **kw: (flown.append(np.array(pwm, dtype=np.float64)), step(pwm, **kw))[1]
    from flightsim.constants import action_to_pwm

    actions = ACTIONS * 5
    _, obs, _ = rollout(env, actions, {"perturbations": {"command_loss_probability": 0.3}})
    sent = [action_to_pwm(np.asarray(a, dtype=np.float64)) for a in actions]
    held = 0
    for k, f in enumerate(flown):
        if np.allclose(f, sent[k]):
            continue
        assert k > 0 and np.allclose(f, flown[k - 1]), f"step {k} flew neither its command nor the last one"
        held += 1
    assert 0.2 < held / len(actions) < 0.4, held
    prev = obs[:, OBSERVATION_LAYOUT["previous_action"]]
    assert np.allclose(prev, np.asarray(actions, dtype=np.float32))  # what it sent, not what flew
    flown.clear()
    rollout(env, actions, {"perturbations": {"command_loss_probability": 0.0}})
    assert all(np.allclose(f, s) for f, s in zip(flown, sent, strict=True))
    with pytest.raises(ValueError, match="command_loss_probability"):
        env.reset(options={"perturbations": {"command_loss_probability": 1.0}})
    with pytest.raises(ValueError, match="command_loss_probability"):
        DomainRandomization.from_dict({"command_loss_probability": [0.0, 1.5]})
    drawn = ArDroneGoToTargetEnv(domain_randomization=DR_PRESETS["lossy_link"])
    drawn.reset(seed=3)
    losses = []
    for _ in range(40):
        drawn.reset()
        losses.append(drawn.perturbations.command_loss_probability)
    assert all(0 <= x <= 0.3 for x in losses) and 5 <= losses.count(0.0) <= 20 and max(losses) > 0.2


def test_observation_noise_reaches_the_observation_not_the_physics():
    env = ArDroneGoToTargetEnv()
    clean_s, clean_o, _ = rollout(env, ACTIONS)
    noisy_s, noisy_o, _ = rollout(env, ACTIONS, {"perturbations": {
        "observation_noise": {"position_m": 0.01, "rates_radps": 0.05}}})
    assert np.allclose(clean_s, noisy_s, rtol=0, atol=1e-12)  # the same flight (JSBSim resets to 1e-16)
    d_pos = (noisy_o - clean_o)[:, OBSERVATION_LAYOUT["relative_position_ned"]]
    d_rates = (noisy_o - clean_o)[:, OBSERVATION_LAYOUT["body_rates"]]
    assert 0.006 < d_pos.std() < 0.014 and 0.03 < d_rates.std() < 0.07
    assert np.allclose((noisy_o - clean_o)[:, OBSERVATION_LAYOUT["velocity_ned"]], 0)  # only the groups asked for
    with pytest.raises(ValueError, match="unknown observation noise group"):
        env.reset(options={"perturbations": {"observation_noise": {"altitude": 1.0}}})


@pytest.mark.parametrize("pert, moves", [
    ({"wind_force_ned_n": (0.3, 0.0, 0.0)}, "north"),
    ({"gust_std_n": 0.2, "gust_time_constant_s": 0.5}, "any"),
    ({"model_options": {"mass_scale": 1.2}}, "down"),
    ({"model_options": {"inertia_scale": (1.5, 1.5, 1.2)}}, "any"),
    ({"model_options": {"thrust_scale": (0.85, 1.0, 1.0, 1.0)}}, "any"),
    ({"model_options": {"motor_time_constant_s": 0.05}}, "any"),
])
def test_each_model_error_changes_the_flight_the_way_it_should(pert, moves):
    env = ArDroneGoToTargetEnv()
    nominal, _, _ = rollout(env, ACTIONS)
    perturbed, _, _ = rollout(env, ACTIONS, {"perturbations": pert})
    assert np.abs(perturbed - nominal).max() > 1e-3, pert  # position, attitude, velocity or rates
    d = perturbed[-1, 0:3] - nominal[-1, 0:3]
    if moves == "north":
        assert d[0] > 0.05  # pushed along +north
    elif moves == "down":
        assert d[2] > 0.05  # heavier: sinks (NED z grows)


def test_gusts_and_randomisation_are_reproducible_from_the_seed():
    dr = DomainRandomization.from_dict({"mass_scale": [0.8, 1.2], "action_delay_steps": [0, 2],
                                        "gust_std_n": [0.0, 0.1], "wind_force_n": [0, 0.4]})
    a = ArDroneGoToTargetEnv(domain_randomization=dr)
    b = ArDroneGoToTargetEnv(domain_randomization=dr)
    drawn = []
    for env in (a, b):
        env.reset(seed=5)
        seq = [env.perturbations]
        for _ in range(4):
            env.reset()
            seq.append(env.perturbations)
        drawn.append(seq)
    assert drawn[0] == drawn[1]
    assert len({p.model_options.mass_scale for p in drawn[0]}) == 5
    assert all(0.8 <= p.model_options.mass_scale <= 1.2 and 0 <= p.action_delay_steps <= 2 for p in drawn[0])
    s1, _, _ = rollout(a, ACTIONS, {"perturbations": {"gust_std_n": 0.2}})
    s2, _, _ = rollout(b, ACTIONS, {"perturbations": {"gust_std_n": 0.2}})
    assert np.array_equal(s1, s2)
    with pytest.raises(ValueError, match="unknown domain randomisation"):
        DomainRandomization.from_dict({"mass": [1, 2]})
    with pytest.raises(ValueError, match="range"):
        DomainRandomization.from_dict({"mass_scale": [1.2, 0.8]})


def test_the_general_preset_draws_physical_models():
    env = ArDroneGoToTargetEnv(domain_randomization=DR_PRESETS["general"])
    env.reset(seed=0)
    for _ in range(50):
        env.reset()  # the model refuses unphysical inertia: every draw must pass
    assert isinstance(env.perturbations, Perturbations)


def test_info_says_how_an_episode_ended():
    env = ArDroneGoToTargetEnv(max_steps=5)
    _, _, infos = rollout(env, [np.zeros(4)] * 5)
    assert [i["termination"] for i in infos] == [None] * 4 + ["timeout"]
    env = ArDroneGoToTargetEnv(termination_distance_m=1.0)
    env.reset(options={"start_state": START})
    while True:
        _, _, term, trunc, info = env.step(np.ones(4, dtype=np.float32))  # full throttle: away
        if term or trunc:
            break
    assert info["termination"] == "distance"
    env = ArDroneGoToTargetEnv()
    env.reset(options={"start_state": START})
    while True:
        _, _, term, trunc, info = env.step(-np.ones(4, dtype=np.float32))  # motors idle: it falls
        if term or trunc:
            break
    assert info["termination"] == "crash"


def test_general_observation_carries_target_velocity_heading_error_and_the_error_integral():
    env = ArDroneGoToTargetEnv(observation="general")
    path = np.array([np.asarray(PAPER_TARGET_NED) + [0.02 * k, 0.0, 0.0] for k in range(60)])
    vel = np.tile([0.4, 0.0, 0.0], (60, 1))
    obs, _ = env.reset(options={"start_state": START, "target_path_ned": path, "target_velocity_ned": vel,
                                "target_yaw_rad": 1.0})
    assert obs.shape == (30,)
    assert np.allclose(obs[22:25], [0.4, 0.0, 0.0])
    yaw = env.model.raw_state()[8]
    assert np.allclose(obs[25:27], [math.sin(1.0 - yaw), math.cos(1.0 - yaw)], atol=1e-6)
    assert np.allclose(obs[27:30], 0.0)  # START is farther than INTEGRAL_ZONE_M: nothing accumulates
    b = ObservationBuilder("general")
    integral = np.zeros(3)
    for k in range(100):  # inside the zone: the clipped integral of the error
        err = np.array([0.3, -0.2, 0.1]) * (1 if k < 60 else -1)
        o = b.observe(err, (0, 0, 0), np.eye(3), (0, 0, 0), (0, 0, 0))
        b.applied(np.zeros(4))
        integral = np.clip(integral + 0.05 * err, -INTEGRAL_LIMIT_M_S, INTEGRAL_LIMIT_M_S)
        assert np.allclose(o[27:30], integral, atol=1e-6)
    assert np.isclose(integral[0], INTEGRAL_LIMIT_M_S - 40 * 0.05 * 0.3)  # it hit the limit, then unwound
    for _ in range(5):  # outside the zone: no wind-up, the integral decays
        o = b.observe((5, 5, 5), (0, 0, 0), np.eye(3), (0, 0, 0), (0, 0, 0))
        b.applied(np.zeros(4))
    assert np.allclose(o[27:30], integral * INTEGRAL_DECAY ** 5, atol=1e-6)
    paper = ArDroneGoToTargetEnv()
    assert paper.reset(options={"start_state": START})[0].shape == (22,)


def test_an_actor_records_its_observation_and_refuses_another():
    w = [(np.zeros((30, 8)), np.zeros(8)), (np.zeros((8, 4)), np.zeros(4))]
    assert NumpyActor(w, {"observation_layout": "general", "observation_version": 2}).observation == "general"
    with pytest.raises(ValueError, match="recorded layout 'paper' has 22"):
        NumpyActor(w)
    with pytest.raises(ValueError, match="unknown observation layout"):
        NumpyActor(w, {"observation_layout": "v9"})
    with pytest.raises(ValueError, match="'general' version 1; this build defines version 2"):
        NumpyActor(w, {"observation_layout": "general", "observation_version": 1})


def test_evaluators_take_wrapped_envs_and_the_pid_sees_the_sensors():
    from firmware_bridge.pid_agents import PidAgent
    from training.evaluate import EpisodeSpec, make_env, run_episodes

    agent = PidAgent()
    specs = [EpisodeSpec(START, {"max_steps": 60})]
    plain = run_episodes(agent, specs)[0]
    wrapped = run_episodes(agent, specs, make=lambda: gym.wrappers.RecordEpisodeStatistics(make_env(agent)))[0]
    assert np.allclose(plain.distances, wrapped.distances)
    noisy = run_episodes(agent, [EpisodeSpec(START, {"max_steps": 60, "perturbations": {
        "observation_noise": {"position_m": 0.05}}})])[0]
    assert not np.allclose(plain.distances, noisy.distances, atol=1e-4)  # noise reaches the PID


def test_the_curriculum_share_picks_the_paper_task_or_the_general_one():
    env = ArDroneGoToTargetEnv(observation="general", task="general")
    env.general_task_share = 0.0  # the curriculum's start: the paper's starts around its target
    targets = []
    for seed in range(20):
        env.reset(seed=seed)
        targets.append(env.target_ned.copy())
    assert all(np.allclose(t, PAPER_TARGET_NED) for t in targets)
    env.general_task_share = 0.5
    moved = 0
    for seed in range(40):
        env.reset(seed=seed)
        moved += not np.allclose(env.target_ned, PAPER_TARGET_NED)
    assert 10 <= moved <= 30  # about half drawn from the general task


def test_the_general_task_flies_the_papers_shapes_turned_and_placed_anywhere():
    """A share of the moving targets follow one of the paper's paths: at its speed (0.2-2 m/s),
    with its velocity, from the drawn target, turned to any heading, never below 0.8 m."""
    from training.env import PAPER_SHAPE_SHARE, paper_shape_path, sample_general_task

    rng = np.random.default_rng(5)
    headings = []
    for _ in range(60):
        pos, vel = paper_shape_path(rng, (1.0, -2.0, -1.0), 250)
        assert pos.shape == vel.shape == (251, 3)
        assert pos[:, 2].max() <= -0.8 + 1e-9
        assert np.allclose(pos[0, :2], (1.0, -2.0))
        assert 0.2 - 1e-6 <= np.linalg.norm(vel[1]) <= 2.0 + 1e-6  # (a line or a sine stops at its end)
        assert np.allclose(pos[-1] - pos[0], (vel[:-1] * 0.05).sum(0), atol=0.15)  # the velocity is the path's
        step = pos[1] - pos[0]
        if np.linalg.norm(step[:2]) > 1e-6:
            headings.append(np.arctan2(step[1], step[0]))
    assert np.ptp(headings) > 4.0  # any heading
    # a smooth random path climbs at 0.3 rad at most (<= 0.6 m/s up or down): faster is a sine
    tasks = [sample_general_task(rng, 250) for _ in range(600)]
    moving = [t for t in tasks if "target_velocity_ned" in t]
    sines = sum(np.abs(t["target_velocity_ned"][:, 2]).max() > 0.65 for t in moving)
    assert 0.3 * len(tasks) <= len(moving) <= 0.7 * len(tasks)
    assert 0.03 * len(moving) <= sines <= PAPER_SHAPE_SHARE * len(moving) / 3 * 1.5, (sines, len(moving))


def test_the_general_task_turns_some_starts_over_and_gives_them_room():
    """About a tenth of the general task's starts are tilted beyond 90 degrees (up to upside
    down), each 3-7 m up; the rest stay within 90 degrees and at least 1 m up; a tenth start on
    the target, level and at rest (a yaw step at hover when a target yaw is drawn)."""
    from training.env import sample_general_task

    rng = np.random.default_rng(4)
    over = on_target = 0
    n = 600
    for _ in range(n):
        task = sample_general_task(rng, 250)
        start = task["start_state"]
        target = task["target_ned"] if "target_ned" in task else task["target_path_ned"][0]
        on_target += bool(np.allclose(start.position_ned_m, target) and np.allclose(start.quaternion_wxyz[1:3], 0))
        w, x, y, z = start.quaternion_wxyz
        body_z_down = 1 - 2 * (x * x + y * y)  # the body z axis's NED z component: cos(tilt)
        assert start.position_ned_m[2] <= -1.0
        if body_z_down < 0:
            over += 1
            assert -7.0 <= start.position_ned_m[2] <= -3.0
    assert 0.06 * n <= over <= 0.14 * n
    assert 0.06 * n <= on_target <= 0.14 * n
