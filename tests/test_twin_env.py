"""The twin's vector env (training/twin_env.py) against ArDroneGoToTarget-v0: the same
observation, reward and termination from the same state, Gymnasium 1.x's autoreset, whole
episodes of the shipped default policy and the PID from 8 of the paper's 216 starts, and, in
lockstep from the same seeds and options across an autoreset, each perturbation (drawn per
vehicle) and the general task (moving targets, target yaw, its curriculum and randomisation)
(``python -m tests.test_twin_env`` prints the figures over 20 starts and 250 steps)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from firmware_bridge.pid_agents import PidAgent
from policy.actor import load_actor
from training.env import ArDroneGoToTargetEnv, paper_shape_path
from training.evaluate import EpisodeSpec, PolicyAgent, run_episodes
from training.perturbations import DR_PRESETS
from training.protocols import robustness_start_states
from training.twin_env import TwinGoToTargetVectorEnv

STARTS = robustness_start_states()[::27]


def _fly_twin(agent, layout, starts=STARTS):
    env = TwinGoToTargetVectorEnv(len(starts), observation=layout)
    obs, _ = env.reset(options={"start_states": starts})
    for i in range(env.num_envs):
        agent.reset(i, env.setpoints[i])
    dist = np.full((250, env.num_envs), np.nan)
    alive = np.ones(env.num_envs, dtype=bool)
    for k in range(250):
        obs, _, term, trunc, info = env.step(agent.act(obs, env.setpoints, list(range(env.num_envs))))
        dist[k, alive] = info["distance_m"][alive]
        alive &= ~(term | trunc)
    return dist


def _compare(agent, layout, starts=STARTS):
    ref = run_episodes(agent, [EpisodeSpec(s) for s in starts], parallel=len(starts))
    twin = _fly_twin(agent, layout, starts)
    ref_mean = np.array([r.mean_distance_m for r in ref])
    return ref_mean, np.nanmean(twin, axis=0), ref, twin


def test_default_policy_and_pid_fly_the_same_episodes_on_the_twin():
    actor = load_actor("default")
    for agent, layout in ((PolicyAgent(actor), actor.observation), (PidAgent(), "paper")):
        ref_mean, twin_mean, ref, twin = _compare(agent, layout)
        assert all(r.survived for r in ref) and not np.isnan(twin[-1]).any()
        # measured over 20 starts: episode means within 3e-8 m, traces within 6e-7 m (rounding,
        # amplified over 12.5 s of closed loop)
        assert np.abs(twin_mean - ref_mean).max() < 1e-6, (agent.name, np.abs(twin_mean - ref_mean).max())
        trace_err = max(np.abs(twin[:, i] - r.distances).max() for i, r in enumerate(ref))
        assert trace_err < 1e-5, (agent.name, trace_err)


@pytest.mark.parametrize("layout,reward", [("general", {}), ("history", {"reward_fn": "general", "reward_weights": {
    "action_change": 0.5}})])
def test_observation_reward_and_termination_match_the_jsbsim_env(layout, reward):
    rng = np.random.default_rng(0)
    starts = robustness_start_states()[::27]
    vec = TwinGoToTargetVectorEnv(len(starts), observation=layout, **reward)
    obs, _ = vec.reset(options={"start_states": starts})
    envs = [ArDroneGoToTargetEnv(observation=layout, **reward) for _ in starts]
    ref = np.array([e.reset(options={"start_state": s})[0] for e, s in zip(envs, starts, strict=True)])
    assert np.abs(obs - ref).max() < 1e-6
    for _ in range(5):
        a = rng.uniform(-0.3, 0.3, (len(starts), 4)).astype(np.float32)
        obs, rew, term, trunc, info = vec.step(a)
        out = [e.step(a[i]) for i, e in enumerate(envs)]
        assert np.abs(obs - np.array([o[0] for o in out])).max() < 1e-5
        assert np.abs(rew - np.array([o[1] for o in out])).max() < 1e-5
        assert list(term) == [o[2] for o in out] and list(trunc) == [o[3] for o in out]


PERTURBATIONS = {  # each drawn per vehicle and per episode (a DomainRandomization), or fixed for all
    "action_delay": {"domain_randomization": {"action_delay_steps": (1, 3)}},
    "lost_commands": {"domain_randomization": {"command_loss_probability": (0.1, 0.4)}},
    "observation_noise": {"domain_randomization": {
        "position_noise_m": (0.0, 0.02), "velocity_noise_mps": (0.0, 0.05), "attitude_noise_rad": (0.0, 0.02),
        "rates_noise_radps": (0.0, 0.1)}},
    "wind_and_gusts": {"domain_randomization": {"wind_force_n": (0.1, 0.4), "gust_std_n": (0.02, 0.1)}},
    "model_error": {"domain_randomization": {
        "mass_scale": (0.8, 1.2), "inertia_scale": (0.8, 1.2), "motor_thrust_scale": (0.85, 1.0),
        "literature_fits_probability": 0.5, "motor_time_constant_s": (0.01, 0.05)}},
    "drag_and_fixed_force": {"model_options": {"linear_drag_n_per_mps": 0.2,
                                               "external_force_ned_n": (0.1, -0.1, 0.05)}},
    "everything_fixed": {"perturbations": {
        "action_delay_steps": 1, "command_loss_probability": 0.2, "observation_noise": {"position_m": 0.01},
        "wind_force_ned_n": (0.2, 0.0, 0.0), "gust_std_n": 0.05,
        "model_options": {"mass_scale": 1.1, "thrust_scale": (1.0, 0.9, 0.95, 1.0), "motor_time_constant_s": 0.03,
                          "linear_drag_n_per_mps": 0.1}}},
    "general_preset": {"domain_randomization": DR_PRESETS["general"]},
}


def lockstep(n: int = 4, steps: int = 80, seed: int = 3, vehicles=None, general_task_share: float = 1.0,
             **env_kwargs):
    """n ArDroneGoToTarget-v0 envs (env i reset with seed + i) and the twin (reset with seed) in
    lockstep under the default policy's actions on the JSBSim envs' observations, each JSBSim env
    reset where its episode ended (the twin's autoreset): the largest observation and reward
    differences (but on a crash's last step), and the number of episodes begun."""
    actor = load_actor("default")
    kw = {"observation": actor.observation, "max_steps": 40, **env_kwargs}
    envs = [ArDroneGoToTargetEnv(**kw) for _ in range(n)]
    vec = TwinGoToTargetVectorEnv(n, **kw)
    for e in (*envs, vec):
        e.general_task_share = general_task_share
    ref = np.array([e.reset(seed=seed + i, options=vehicles and vehicles[i])[0] for i, e in enumerate(envs)])
    obs, _ = vec.reset(seed=seed, options=vehicles and {"vehicles": vehicles})
    obs_err, rew_err, episodes, done = float(np.abs(obs - ref).max()), 0.0, n, np.zeros(n, dtype=bool)
    moving = 0
    for _ in range(steps):
        moving += sum(p is not None for p in vec._paths)
        a = actor.act_batch(ref)
        obs, rew, term, trunc, info = vec.step(a)
        out = [(e.reset()[0], 0.0, False, False) if done[i] else e.step(a[i])[:4] for i, e in enumerate(envs)]
        episodes += int(done.sum())
        ref = np.array([o[0] for o in out])
        assert list(term) == [o[2] for o in out] and list(trunc) == [o[3] for o in out]
        flying = ~info["crashed"]  # a floor strike's last step: the floor's friction is not matched
        obs_err = max(obs_err, float(np.abs(obs - ref)[flying].max(initial=0.0)))
        rew_err = max(rew_err, float(np.abs(rew - np.array([o[1] for o in out]))[flying].max(initial=0.0)))
        done = term | trunc
    lockstep.moving_vehicle_steps = moving
    return obs_err, rew_err, episodes


@pytest.mark.parametrize("name", sorted(PERTURBATIONS))
def test_each_perturbation_flies_the_same_on_the_twin(name):
    obs_err, rew_err, episodes = lockstep(**PERTURBATIONS[name])
    assert episodes > 4  # an autoreset: a second draw per vehicle
    assert obs_err < 1e-5 and rew_err < 1e-5, (name, obs_err, rew_err)


GENERAL = {"task": "general", "reward_fn": "general"}
GENERAL_REWARD_TOLERANCE = 5e-5
"""The general reward's precision bonus (0.5 exp(-(d / 0.1 m)^2)) turns a distance error into up
to 4.3 x the reward error; the twin's positions drift from JSBSim's by up to ~4e-6 m over the
40-step episodes here (a vertical acceleration ~2e-7 m/s^2 apart at the general task's far
targets): measured 1.6e-5 at most."""


@pytest.mark.parametrize("case", [{}, {"general_task_share": 0.5}, {"domain_randomization": DR_PRESETS["general"]}],
                         ids=["general", "curriculum", "randomised"])
def test_the_general_task_flies_the_same_on_the_twin(case):
    obs_err, rew_err, episodes = lockstep(n=6, **GENERAL, **case)
    assert episodes > 6 and lockstep.moving_vehicle_steps > 0  # moving targets among the draws
    assert obs_err < 1e-5 and rew_err < GENERAL_REWARD_TOLERANCE, (case, obs_err, rew_err)


def test_reset_options_per_vehicle_a_moving_target_and_a_target_yaw():
    rng = np.random.default_rng(1)
    vehicles = []
    for s in STARTS[:4]:
        pos, vel = paper_shape_path(rng, s.position_ned_m + (0.3, 0.0, -0.2), 60)
        vehicles.append({"start_state": s, "target_path_ned": pos, "target_velocity_ned": vel,
                         "target_yaw_rad": float(rng.uniform(-3, 3))})
    obs_err, rew_err, _ = lockstep(steps=50, vehicles=vehicles, **GENERAL)
    assert lockstep.moving_vehicle_steps == 4 * 50
    assert obs_err < 1e-5 and rew_err < GENERAL_REWARD_TOLERANCE, (obs_err, rew_err)


def test_autoreset_is_next_step_and_the_id_is_registered():
    vec = gym.make_vec("training:ArDroneGoToTargetTwin-v0", num_envs=2, vectorization_mode="vector_entry_point")
    vec.reset(seed=0)
    env = vec.unwrapped if hasattr(vec, "unwrapped") else vec
    env.max_steps[:] = 3
    for _ in range(3):
        obs, rew, term, trunc, _ = vec.step(np.zeros((2, 4), dtype=np.float32))
    assert trunc.all()
    obs, rew, term, trunc, info = vec.step(np.ones((2, 4), dtype=np.float32))
    assert not term.any() and not trunc.any() and (rew == 0).all() and (env.steps == 0).all()
    assert (obs[:, 18:22] == 0).all()  # a new episode: no previous action


if __name__ == "__main__":
    import json

    for name, kwargs in sorted({**PERTURBATIONS, "general_task": GENERAL}.items()):
        o, r, k = lockstep(steps=250, **kwargs)
        print(json.dumps({"perturbation": name, "episodes": k, "max_obs_diff": o, "max_reward_diff": r}))

    actor = load_actor("default")
    for agent, layout in ((PolicyAgent(actor), actor.observation), (PidAgent(), "paper")):
        ref_mean, twin_mean, ref, twin = _compare(agent, layout, robustness_start_states()[::11][:20])
        print(json.dumps({"agent": agent.name, "episodes": len(ref), "jsbsim_mean_distance_m": float(ref_mean.mean()),
                          "twin_mean_distance_m": float(twin_mean.mean()),
                          "max_episode_mean_diff_m": float(np.abs(twin_mean - ref_mean).max()),
                          "max_trace_diff_m": float(max(np.abs(twin[:, i] - r.distances).max()
                                                        for i, r in enumerate(ref)))}))
