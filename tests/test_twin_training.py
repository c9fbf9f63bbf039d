"""Training and evaluation on the twin (issue #24): the batched observation and rewards equal
the per-vehicle definitions, Gymnasium's same-step autoreset stores the true last observation,
a protocol flown on the twin gives JSBSim's figures, and a twin training run is the JSBSim run's
transitions (same seeds, same episode draws) and judges its best actor on JSBSim."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from firmware_bridge.pid_agents import PidAgent
from policy.actor import load_actor
from policy.observation import BatchObservationBuilder, ObservationBuilder
from training import evaluate as E
from training.protocols import robustness_start_states
from training.rewards import REWARDS, RewardWeights
from training.sac_config import RECIPES, SACConfig
from training.trainer import make_training_envs, train
from training.twin_env import TwinGoToTargetVectorEnv
from training.vec_env import step_and_store

TINY = {"total_env_steps": 1600, "learning_starts": 800, "num_envs": 8, "batch_size": 64,
        "critic_hidden": [32, 32], "actor_hidden": [16, 16], "eval_every_env_steps": 800,
        "checkpoint_every_env_steps": 800, "buffer_size": 5000, "compile": False}


@pytest.mark.parametrize("layout", ["paper", "general", "history"])
def test_the_batched_observation_is_the_single_builders_row_by_row(layout):
    rng = np.random.default_rng(4)
    n, steps = 12, 40
    batch, singles = BatchObservationBuilder(layout, n), [ObservationBuilder(layout) for _ in range(n)]
    target = rng.uniform(-1, 1, (n, 3))
    for k in range(steps):
        pos = target + rng.normal(0, 0.3 if k % 2 else 1.0, (n, 3))  # inside and outside the integral's zone
        rot, rates, vel = rng.normal(size=(n, 9)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        yaw, target_yaw, target_vel = rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.normal(size=(n, 3))
        index = np.arange(n) if k % 3 else np.arange(0, n, 2)  # some steps only some vehicles
        got = batch.observe(index, pos[index], target[index], rot[index], rates[index], vel[index], yaw[index],
                            target_vel[index], target_yaw[index])
        want = np.array([singles[i].observe(pos[i], target[i], rot[i], rates[i], vel[i], yaw[i], target_vel[i],
                                            target_yaw[i]).copy() for i in index])
        assert np.array_equal(got, want), np.abs(got - want).max()
        action = rng.uniform(-1, 1, (n, 4))
        batch.applied(index, action[index])
        for i in index:
            singles[i].applied(action[i])
        if k == 20:
            batch.reset([1, 5])
            singles[1].reset()
            singles[5].reset()
    none = np.arange(0)  # a step on which no vehicle of the batch flies (the twin's lockstep parity has them)
    states = (np.empty((0, m)) for m in (3, 3, 9, 3, 3))
    empty = batch.observe(none, *states, np.empty(0), np.empty((0, 3)), np.empty(0))
    assert empty.shape == (0, batch.size)


@pytest.mark.parametrize("cusp", [0.0, 0.5])
def test_every_reward_takes_arrays_and_gives_the_scalar_figures(cusp):
    rng = np.random.default_rng(0)
    d, p, q, r = rng.uniform(0, 3, 50), *rng.normal(size=(3, 50))
    w = RewardWeights(precision_cusp=cusp)
    for name, fn in REWARDS.items():
        batch = fn(d, p, q, r, w)
        single = np.array([fn(float(d[i]), float(p[i]), float(q[i]), float(r[i]), w) for i in range(50)])
        assert np.allclose(batch, single, rtol=0, atol=1e-12), name


def test_the_precision_cusp_pays_for_the_last_millimetre():
    """The Gaussian bonus is flat at the target (a millimetre closer earns ~0 of it); the cusp's
    slope there is cusp / scale per metre, on top of the distance term's 1."""
    plain, cusp = RewardWeights(), RewardWeights(precision_cusp=0.5)
    for fn in (REWARDS["precision"], REWARDS["general"]):
        gain_plain = fn(0.0, 0, 0, 0, plain) - fn(0.001, 0, 0, 0, plain)
        gain_cusp = fn(0.0, 0, 0, 0, cusp) - fn(0.001, 0, 0, 0, cusp)
        assert gain_plain == pytest.approx(0.001 + 0.5 * (1 - math.exp(-1e-4)), rel=1e-6)  # the distance term
        assert gain_cusp - gain_plain == pytest.approx(0.5 * (1 - math.exp(-0.01)), rel=1e-6)  # ~ 5 per m
        assert fn(0.3, 1, 2, 3, plain) == fn(0.3, 1, 2, 3, RewardWeights(precision_cusp=0.0))


def test_same_step_autoreset_is_next_step_one_step_sooner():
    """SAME_STEP's final_obs is NEXT_STEP's last observation, and its returned observation the one
    NEXT_STEP returns a step later (the same episode draws)."""
    same = TwinGoToTargetVectorEnv(3, autoreset_mode=AutoresetMode.SAME_STEP)
    nxt = TwinGoToTargetVectorEnv(3)
    for env in (same, nxt):
        env.reset(seed=0)
        env.max_steps[:] = [2, 3, 3]
    act = np.full((3, 4), 0.1, dtype=np.float32)
    for _ in range(2):
        same.step(act)
        nxt.step(act)
    assert same.steps[0] == 0 and nxt.steps[0] == 2  # vehicle 0 ended: restarted at once vs next step
    obs, rew, term, trunc, info = same.step(act)
    last, _, _, trunc_n, _ = nxt.step(act)  # vehicles 1, 2 end here; vehicle 0 restarts
    assert trunc.tolist() == trunc_n.tolist() == [False, True, True]
    assert info["_final_obs"].tolist() == [False, True, True]
    assert np.array_equal(info["final_obs"][1:], last[1:]) and (info["final_obs"][0] == 0).all()
    assert np.allclose(last[1:, 18:22], 0.1) and (obs[1:, 18:22] == 0).all()  # the new episodes' start
    first, rew_n, _, _, _ = nxt.step(act)  # NEXT_STEP's restart of vehicles 1, 2
    assert np.array_equal(obs[1:], first[1:]) and (rew_n[1:] == 0).all()


def test_a_protocol_on_the_twin_gives_jsbsims_figures():
    specs = [E.EpisodeSpec(s, dict(E.PAPER_EPISODE)) for s in robustness_start_states()[::24]]
    for agent in (E.PolicyAgent(load_actor("default")), PidAgent()):
        ref = E.run_episodes(agent, specs, parallel=len(specs))
        twin = E.run_episodes(agent, specs, simulator="twin")
        for a, b in zip(ref, twin, strict=True):
            assert a.survived == b.survived and a.steps == b.steps
            # measured: 1e-7 m (the twin's one-step parity, over 10 s of closed loop)
            assert abs(a.mean_distance_m - b.mean_distance_m) < 1e-5 and abs(a.eval_return - b.eval_return) < 1e-3
    with pytest.raises(ValueError, match="unknown simulator"):
        E.run_episodes(agent, specs, simulator="gazebo")
    with pytest.raises(ValueError, match="record=True needs the JSBSim"):
        E.run_episodes(agent, specs, record=True, simulator="twin")


@pytest.mark.parametrize("task", ["paper", "general"])
def test_the_twin_trains_on_the_transitions_jsbsim_gives(task):
    """Same config and seed on both simulators: the stored transitions agree to the twin's
    rounding (the same episode draws, the same autoreset)."""
    from training.sac import ReplayBuffer

    extra = {} if task == "paper" else {"task": "general", "observation": "general", "reward": "general",
                                        "domain_randomization": "general"}
    bufs = {}
    for sim in ("jsbsim", "twin"):
        cfg = SACConfig.from_dict({**TINY, **extra, "simulator": sim})
        vec = make_training_envs(cfg, seed=7)
        obs = vec.reset()
        buf = ReplayBuffer(2000, obs.shape[1])
        acts = np.random.default_rng(0).uniform(-0.3, 0.1, (120, cfg.num_envs, 4)).astype(np.float32)
        for a in acts:
            obs = step_and_store(vec, obs, a, buf)[0]
        bufs[sim] = buf.state()
    a, b = ({k: v.numpy() for k, v in bufs[sim].items() if k != "pos"} for sim in ("jsbsim", "twin"))
    assert a["done"].sum() > 0 and np.array_equal(a["done"], b["done"]), "episodes end on the same steps"
    live = a["done"] == 0
    assert np.abs(a["obs"] - b["obs"]).max() < 1e-4
    assert np.abs(a["next_obs"][live] - b["next_obs"][live]).max() < 1e-4
    # a crash's last observation is the floor's impact (with JSBSim's friction solver on the
    # twin): measured 2.7e-4 on rates of ~13 rad/s, its rewards within 3e-5
    assert np.abs(a["next_obs"] - b["next_obs"]).max() < 1e-3
    assert np.abs(a["rew"] - b["rew"]).max() < 1e-4


def test_a_twin_run_is_judged_on_jsbsim(tmp_path):
    cfg = SACConfig.from_dict({**TINY, "simulator": "twin"})
    state = train(cfg, tmp_path, progress=False)
    judged = json.loads((tmp_path / "jsbsim_eval.json").read_text())
    assert state.jsbsim_eval == judged and judged["episodes"] == 216
    assert json.loads((tmp_path / "config.json").read_text())["simulator"] == "twin"
    with pytest.raises(ValueError, match="simulator"):
        SACConfig.from_dict({"simulator": "gazebo"})


def test_the_fast_twin_recipe_is_fast_with_more_vehicles_and_fewer_updates_per_step():
    """fast-twin = fast on the twin with 8x the vehicles and 1/4 the updates per env step (each
    update sees ~4x fresher data; the twin's steps are nearly free): nothing else differs."""
    fast, twin = RECIPES["fast"], RECIPES["fast-twin"]
    changed = {f.name for f in dataclasses.fields(SACConfig) if getattr(fast, f.name) != getattr(twin, f.name)}
    assert changed == {"recipe", "simulator", "num_envs", "updates_per_env_step", "total_env_steps",
                       "eval_every_env_steps", "checkpoint_every_env_steps", "torch_threads"}
    assert twin.simulator == "twin" and twin.num_envs == 8 * fast.num_envs
    assert twin.updates_per_env_step == fast.updates_per_env_step / 4
    assert SACConfig.from_dict({"recipe": "fast-twin"}) == twin


def test_noisy_and_lossy_protocols_are_seeded_and_the_same_on_both_simulators():
    """Spec i draws its noise and lost commands from seed i: a protocol's figures repeat from run
    to run (they did not before: one rerun of 'command loss 20%' survived 214 of 216) and the twin
    draws the same as JSBSim."""
    errors = E.model_errors()
    agent = E.PolicyAgent(load_actor("paper"))
    for name in ("noise 1 cm, 0.05 rad/s", "command loss 20%"):
        specs = [E.EpisodeSpec(s, {**E.PAPER_EPISODE, "perturbations": errors[name]})
                 for s in robustness_start_states()[::27]]
        first, again = (E.run_episodes(agent, specs, parallel=len(specs)) for _ in range(2))
        twin = E.run_episodes(agent, specs, simulator="twin")
        for a, b, c in zip(first, again, twin, strict=True):
            assert np.array_equal(a.distances, b.distances), name
            assert a.steps == c.steps and np.abs(a.distances - c.distances).max() < 1e-5, name
        other = E.run_episodes(agent, specs, parallel=len(specs), seed=100)
        assert any(not np.array_equal(a.distances, b.distances) for a, b in zip(first, other, strict=True))


def test_the_asymmetric_critic_sees_each_episodes_draws_and_the_actor_only_the_observation(tmp_path):
    """privileged_critic (issue #23): each stored row carries its episode's model errors and link
    (twin_env.PRIVILEGED_VALUES, the draws the env flew), the critics read them, the actor and the
    saved policy take the observation alone."""
    from training.sac import ReplayBuffer
    from training.twin_env import PRIVILEGED_VALUES

    cfg = SACConfig.from_dict({**TINY, "simulator": "twin", "observation": "history", "privileged_critic": True,
                               "domain_randomization": "delay"})
    vec = make_training_envs(cfg, seed=5)
    obs = vec.reset()
    width = cfg.critic_observation_size()
    buffer = ReplayBuffer(400, width)
    assert width == 46 + len(PRIVILEGED_VALUES)
    drawn = []
    for _ in range(30):
        drawn.append([(p.action_delay_steps, p.model_options.mass_scale if p.model_options else 1.0)
                      for p in vec.env.perturbations])
        obs, *_ = step_and_store(vec, obs, np.zeros((cfg.num_envs, 4), np.float32), buffer)
    rows = buffer.rows[:buffer.size].numpy()
    priv = rows[:, 46:width]
    delay, mass = PRIVILEGED_VALUES.index("action_delay_steps"), PRIVILEGED_VALUES.index("mass_scale")
    want = np.array([d for step in drawn for d in step])
    assert np.array_equal(priv[:, delay], want[:, 0]) and np.allclose(priv[:, mass], want[:, 1])
    assert len(set(want[:, 0])) > 1 and len(set(np.round(want[:, 1], 3))) > 1  # the draws differ per episode
    next_priv = rows[:, 46 + width + 6:2 * width + 6]  # [obs | act | rew | done | next_obs | expert]
    assert np.array_equal(next_priv, priv)  # s' is the same episode's
    state = train(cfg, tmp_path, progress=False, log_fn=lambda m: None)
    assert state.env_steps == cfg.total_env_steps
    actor = load_actor(str(tmp_path / "best_actor.npz"))
    assert actor.observation == "history" and actor.act(np.zeros(46, np.float32)).shape == (4,)


def test_residual_anchor_labels_each_stored_state_with_the_base_policys_action(tmp_path):
    """residual_anchor (issue #23): every transition the residual run stores carries the frozen
    base's action in its state as the anchor's label (the actor's loss reads it as the BC tests pin)."""
    import torch

    cfg = SACConfig.from_dict({**TINY, "simulator": "twin", "observation": "history", "residual_base": "clone",
                               "residual_anchor": 2.5, "domain_randomization": "delay"})
    state = train(cfg, tmp_path, progress=False, log_fn=lambda m: None)
    assert state.env_steps == cfg.total_env_steps
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    obs, labels = ck["buffer"]["obs"].numpy(), ck["buffer"]["expert"].numpy()
    base = load_actor("clone")
    n = len(obs)
    assert n == cfg.total_env_steps
    assert np.abs(labels - base.act_batch(obs[:, :30])).max() < 1e-5 and np.abs(labels).max() > 0.01
    with pytest.raises(ValueError, match="residual_anchor needs residual_base"):
        SACConfig.from_dict({**TINY, "residual_anchor": 1.0})
