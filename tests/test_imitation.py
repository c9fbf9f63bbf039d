"""Learning from a demonstrator (training/imitation.py, ``SACConfig.imitation``): the section's
config and its loading, the cloning loss and its schedule, the anchor in SAC's actor loss,
DAgger from the PIDs, and a SIGTERM during the imitation."""

from __future__ import annotations

import json
import os
import signal
import subprocess

import numpy as np
import pytest
import torch

from tests.sitl import ROOT, UAV
from tests.test_sac import TINY
from training.imitation import ExpertLabels, imitate_expert
from training.sac import ReplayBuffer
from training.sac_config import SACConfig
from training.sac_fast import make_agent
from training.trainer import RunState, load_checkpoint


def test_demonstrations_are_checked():
    for bad, message in (({"demonstrator": "mpc"}, r"imitation\.demonstrator must be one of"),
                         ({"demonstrator": "pid", "variant": "paper"}, "needs variant 'twin_q'"),
                         ({"bc_weight": -1.0}, r"imitation\.bc_weight must be"),
                         ({"rounds": 0}, r"imitation\.rounds must be > 0"),
                         ({"log_std": 3.0}, r"imitation\.log_std must be in"),
                         ({"final_lr": 2e-3}, r"imitation\.final_lr must be a finite number in"),
                         ({"final_lr": 0.0}, r"imitation\.final_lr must be a finite number in"),
                         ({"expert_gains": {"pos_gain": 2}}, "unknown imitation.expert_gains field 'pos_gain'"),
                         ({"expert_gains": {"pos_p": [1, 2]}}, "pos_p must be 3 finite"),
                         ({"expert_gains": {"max_speed_xy": -1}}, "max_speed_xy must be 1 finite"),
                         ({"rounds": "8"}, r"'imitation\.rounds' must be an integer"),
                         ({"round": 8}, r"unknown config field.*imitation\.round'")):
        section = {k: v for k, v in bad.items() if k != "variant"}
        with pytest.raises(ValueError, match=message):
            SACConfig.from_dict({**TINY, "variant": bad.get("variant", "twin_q"), "imitation": section})
    with pytest.raises(ValueError, match="'imitation' must be an object"):
        SACConfig.from_dict({"imitation": [1]})


def test_the_imitation_section_loads_nested_dotted_and_from_the_flat_names_of_older_configs():
    """The shipped weights' train_config.json and older run folders give the section's fields
    flat (``imitation_rounds``, ``demonstrations``, ``bc_weight``, ...); they load into the same
    config as the nested form, which is what a config is written as now; layers merge field by field."""
    from training.sac_config import FLAT_IMITATION_KEYS

    shipped = json.loads((ROOT / "policy" / "weights" / "general" / "train_config.json").read_text())
    assert set(FLAT_IMITATION_KEYS) & set(shipped) and "imitation" not in shipped
    cfg = SACConfig.from_dict(shipped)
    assert cfg.imitation.demonstrator == shipped["demonstrations"]
    assert cfg.imitation.rounds == shipped["imitation_rounds"]
    assert cfg.imitation.expert_gains == shipped["expert_gains"] and cfg.seed == shipped["seed"]
    written = cfg.to_json()
    assert isinstance(written["imitation"], dict) and not set(FLAT_IMITATION_KEYS) & set(written)
    assert SACConfig.from_dict(written) == cfg == SACConfig.from_dict(json.loads(json.dumps(written)))
    nested = SACConfig.from_dict({"recipe": "general", "imitation": {"rounds": 3, "lr": 2e-3}})
    dotted = SACConfig.from_dict({"recipe": "general", "imitation.rounds": 3, "imitation.lr": 2e-3})
    flat = SACConfig.from_dict({"recipe": "general", "imitation_rounds": 3, "imitation_lr": 2e-3})
    assert nested == dotted == flat and nested.imitation.demonstrator == "observation_pid"  # the rest: the recipe's
    layered = SACConfig.from_dict(written, {"imitation": {"rounds": 3}}, {"seed": 9})
    assert layered.imitation.rounds == 3 and layered.imitation.lr == cfg.imitation.lr and layered.seed == 9
    assert layered.differences(cfg) == [f"seed: 9 != {cfg.seed}", f"imitation.rounds: 3 != {cfg.imitation.rounds}"]


def test_each_rounds_cloning_anneals_to_the_final_rate():
    """imitation.final_lr: every round starts at imitation.lr and ends at the final rate along a
    half cosine, falling all the way; without it the rate is constant."""
    from training.imitation import cloning_lr

    cfg = SACConfig.from_dict({**TINY, "imitation": {"lr": 1e-3, "final_lr": 1e-5, "updates_per_round": 101}})
    rates = [cloning_lr(cfg.imitation, u) for u in range(101)]
    assert rates[0] == pytest.approx(1e-3) and rates[-1] == pytest.approx(1e-5)
    assert rates[50] == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert all(a > b for a, b in zip(rates[:-1], rates[1:], strict=True))
    constant = SACConfig.from_dict({**TINY, "imitation": {"lr": 1e-3}})
    assert {cloning_lr(constant.imitation, u) for u in range(0, 2000, 97)} == {1e-3}


def test_the_matching_loss_pulls_by_the_action_error_even_at_the_motor_limits():
    """imitation.loss 'matching': the gradient on the actor's mean is tanh(mean) - label per motor
    (no tanh slope, so a label at a limit still pulls a mean far out), the loss is zero at the fit
    and positive elsewhere; 'squared' keeps the slope, which vanishes out there."""
    from training.imitation import cloning_loss

    class Mean(torch.nn.Module):
        def __init__(self, values):
            super().__init__()
            self.m = torch.nn.Parameter(torch.tensor([values]))

        def forward(self, obs):
            return self.m, self.m

    upright = torch.zeros(1, 30)
    upright[0, 11] = 1.0
    labels = torch.tensor([[0.3, -1.0, 1.0, 0.5]])
    grads = {}
    for loss_name in ("matching", "squared"):
        cfg = SACConfig.from_dict({**TINY, "recipe": "general", "imitation": {"loss": loss_name}}).imitation
        mean = Mean([0.3, 3.0, -3.0, 0.0])  # motors 2 and 3 saturated the wrong way
        loss = cloning_loss(mean, upright, labels, cfg)
        loss.backward()
        grads[loss_name] = mean.m.grad[0]
        assert loss.item() > 0
        fitted = Mean(torch.atanh(torch.tensor([0.3, -0.999999, 0.999999, 0.5])).tolist())
        assert cloning_loss(fitted, upright, labels, cfg).item() == pytest.approx(0.0, abs=1e-4)
    expected = torch.tanh(torch.tensor([0.3, 3.0, -3.0, 0.0])) - labels[0]
    assert torch.allclose(grads["matching"], expected, atol=1e-6)
    assert grads["matching"][1].abs() > 1.9 and grads["squared"][1].abs() < 0.1  # the slope at |mean| = 3
    with pytest.raises(ValueError, match=r"imitation\.loss must be one of"):
        SACConfig.from_dict({**TINY, "imitation": {"loss": "huber"}})


def test_the_anchor_pulls_the_actor_to_the_experts_action():
    """With a large bc_weight, SAC's actor update moves the actor's action to the expert's."""
    cfg = SACConfig.from_dict({**TINY, "actor_lr": 3e-3})
    agent = make_agent(cfg)
    rng = np.random.default_rng(2)
    n = 256
    obs = rng.normal(size=(n, 22)).astype(np.float32)
    expert = np.tile(np.array([[0.5, -0.5, 0.3, -0.3]], np.float32), (n, 1))
    buf = ReplayBuffer(n)
    buf.add(obs, rng.uniform(-1, 1, (n, 4)).astype(np.float32), np.zeros(n, np.float32), obs, np.zeros(n, bool),
            expert)
    gen = torch.Generator().manual_seed(0)

    def gap() -> float:
        with torch.no_grad():
            return float((torch.tanh(agent.actor(torch.from_numpy(obs))[0]) - torch.from_numpy(expert)).abs().mean())

    before = gap()
    agent.bc_weight = 100.0
    for _ in range(300):
        agent.update(buf.sample(64, gen))
    assert gap() < 0.25 * before, (before, gap())


@pytest.mark.parametrize("demonstrator", ["pid", "observation_pid"])
def test_imitation_clones_the_pid_and_warms_the_critics_with_the_actor_held(demonstrator):
    """DAgger from the PID: the first round's actions are the PID's labels, the later rounds
    fly the actor; the cloned actor's actions come close to the PID's on states it has not
    seen and it flies the paper's starts on its own; the critic warm-up moves the critics,
    not the actor."""
    from training.vec_env import VecArDrone

    cfg = SACConfig.from_dict({**TINY, "recipe": "general", "num_envs": 16, "total_env_steps": 10_000,
                               "batch_size": 64, "actor_hidden": [64, 64], "buffer_size": 10_000,
                               "observation": "general",
                               "imitation": {"demonstrator": demonstrator, "final_lr": None,  # constant: 600 updates
                                             "rounds": 3, "env_steps_per_round": 1600, "updates_per_round": 600,
                                             "critic_warmup_updates": 30}})
    torch.manual_seed(0)
    agent = make_agent(cfg)
    env_kwargs = {"observation": "general"}
    vec = VecArDrone(16, seed=3, env_kwargs=env_kwargs)
    held = VecArDrone(16, seed=99, env_kwargs=env_kwargs)  # other episodes, the PID flying
    pid = ExpertLabels(held, cfg)
    h_obs, h_lab, o = [], [], held.reset()
    for _ in range(50):
        a = pid(o)
        h_obs.append(o)
        h_lab.append(a)
        o, _, term, trunc, _ = held.step(a)
        pid.episodes_ended(term | trunc)
    h_obs, h_lab = torch.from_numpy(np.concatenate(h_obs)), torch.from_numpy(np.concatenate(h_lab))

    def gap() -> float:
        with torch.no_grad():
            return float(((torch.tanh(agent.actor(h_obs)[0]) - h_lab) ** 2).sum(1).mean())

    def survivors() -> int:
        test = VecArDrone(16, seed=7, env_kwargs=env_kwargs)
        o, alive = test.reset(), np.ones(16, bool)
        for _ in range(250):
            with torch.no_grad():
                o, _, term, _, _ = test.step(torch.tanh(agent.actor(torch.from_numpy(o))[0]).numpy())
            alive &= ~term
        return int(alive.sum())

    constant = float(((h_lab - h_lab.mean(0)) ** 2).sum(1).mean())  # the best constant action's error
    before, flown_before = gap(), survivors()
    buffer = ReplayBuffer(10_000, 30)
    state = RunState()
    before_warmup = {}

    def log(msg: str) -> None:  # the last round's line comes just before the warm-up
        if "round 3/3" in msg:
            critics = (("q." + k, v) for k, v in agent.q.state_dict().items())
            before_warmup.update({k: v.clone() for k, v in [*agent.actor.state_dict().items(), *critics]})

    class Bar:
        def update(self, n):
            pass

    imitate_expert(agent, vec, vec.reset(), ExpertLabels(vec, cfg), buffer, cfg, state,
                   torch.Generator().manual_seed(1), Bar(), log)
    assert state.env_steps == state.imitation_env_steps == buffer.size == 4800
    after = gap()
    assert after < 0.3 * before and after < 0.3 * constant, (before, constant, after)
    assert flown_before == 0 and survivors() >= 15
    st = buffer.state()
    assert torch.allclose(st["act"][:1600], st["expert"][:1600])  # round 1: the PID flew
    assert not torch.allclose(st["act"][1600:], st["expert"][1600:])  # then the actor
    actor_now = agent.actor.state_dict()
    assert all(torch.equal(v, actor_now[k]) for k, v in before_warmup.items() if not k.startswith("q."))
    q_now = agent.q.state_dict()
    assert any(not torch.equal(v, q_now[k[2:]]) for k, v in before_warmup.items() if k.startswith("q."))


def test_a_run_that_ends_with_the_imitation_skips_the_critic_warm_up():
    """The general recipe stops after its DAgger rounds: no SAC follows, so the critic warm-up
    (there for SAC's first steps) is not spent; the critics stay as initialised."""
    from training.vec_env import VecArDrone

    cfg = SACConfig.from_dict({**TINY, "recipe": "general", "observation": "general", "num_envs": 8,
                               "total_env_steps": 800,
                               "imitation": {"rounds": 1, "env_steps_per_round": 800, "updates_per_round": 20,
                                             "critic_warmup_updates": 50}})
    agent = make_agent(cfg)
    critics = {k: v.clone() for k, v in agent.q.state_dict().items()}
    vec = VecArDrone(8, seed=3, env_kwargs={"observation": "general"})

    class Bar:
        def update(self, n):
            pass

    imitate_expert(agent, vec, vec.reset(), ExpertLabels(vec, cfg), ReplayBuffer(1000, 30), cfg, RunState(),
                   torch.Generator().manual_seed(1), Bar(), lambda msg: None)
    assert all(torch.equal(v, agent.q.state_dict()[k]) for k, v in critics.items())


@pytest.mark.parametrize("log_std", [None, -2.4])
def test_the_imitation_sets_the_exploration_width_when_asked(log_std):
    """imitation.log_std: the cloning fits the actor's log std too, so SAC starts exploring at that
    width; without it the log-std head stays where its initialisation and the cloned trunk put it."""
    from training.vec_env import VecArDrone

    cfg = SACConfig.from_dict({**TINY, "recipe": "general", "observation": "general", "num_envs": 8,
                               "imitation": {"demonstrator": "pid", "rounds": 1, "env_steps_per_round": 800,
                                             "updates_per_round": 300, "critic_warmup_updates": 0,
                                             "log_std": log_std}})
    torch.manual_seed(0)
    agent = make_agent(cfg)
    vec = VecArDrone(8, seed=3, env_kwargs={"observation": "general"})
    buffer = ReplayBuffer(2000, 30)

    class Bar:
        def update(self, n):
            pass

    imitate_expert(agent, vec, vec.reset(), ExpertLabels(vec, cfg), buffer, cfg, RunState(),
                   torch.Generator().manual_seed(1), Bar(), lambda msg: None)
    with torch.no_grad():
        fitted = agent.actor(buffer.state()["obs"][:800])[1]
    if log_std is None:
        assert float((fitted - -2.4).abs().mean()) > 0.5
    else:
        assert float((fitted - log_std).abs().mean()) < 0.1, fitted


def test_expert_gains_go_over_the_firmwares():
    from firmware_bridge.controller import DEFAULT_GAINS

    cfg = SACConfig.from_dict({"imitation": {"expert_gains": {"pos_p": [2.6, 2.6, 2.8], "max_speed_xy": 2}}})
    gains = cfg.imitation.demonstrator_gains()
    assert gains.pos_p == (2.6, 2.6, 2.8) and gains.max_speed_xy == 2.0 and gains.vel_p == DEFAULT_GAINS.vel_p


def test_the_cloning_loss_weights_the_states_turned_over():
    """imitation.inverted_weight: a state with the body z axis above the horizon (R[2,2] < 0)
    counts that many times in the cloning loss; upright ones once; 1.0 is the plain mean."""
    from training.imitation import BODY_Z_DOWN, cloning_loss
    from training.sac import Actor

    torch.manual_seed(0)
    actor = Actor((8,), obs_size=30)
    obs = torch.randn(6, 30)
    obs[:, BODY_Z_DOWN] = torch.tensor([1.0, 0.5, 0.1, -0.1, -1.0, 0.9])
    expert = torch.rand(6, 4) * 2 - 1
    with torch.no_grad():
        err = ((torch.tanh(actor(obs)[0]) - expert) ** 2).sum(1)
    for weight in (1.0, 5.0):
        cfg = SACConfig.from_dict({"recipe": "general", "imitation": {"inverted_weight": weight}}).imitation
        w = torch.tensor([1.0, 1.0, 1.0, weight, weight, 1.0])
        with torch.no_grad():
            assert torch.isclose(cloning_loss(actor, obs, expert, cfg), (w * err).sum() / w.sum())
    with pytest.raises(ValueError, match=r"imitation\.inverted_weight"):
        SACConfig.from_dict({"imitation": {"inverted_weight": 0}})


def test_the_observation_pid_needs_the_general_observation_and_three_gains():
    with pytest.raises(ValueError, match="observation_pid.*'general' observation"):
        SACConfig.from_dict({"imitation": {"demonstrator": "observation_pid"}})
    with pytest.raises(ValueError, match="expert_position_i must be 3"):
        SACConfig.from_dict({"recipe": "general", "imitation": {"expert_position_i": [1.0, 1.0]}})
    with pytest.raises(ValueError, match="expert_position_i.*a list of numbers"):
        SACConfig.from_dict({"recipe": "general", "imitation": {"expert_position_i": "1"}})
    cfg = SACConfig.from_dict({"recipe": "general", "imitation": {"demonstrator": "observation_pid",
                                                                  "expert_position_i": [0.5, 0.5, 2]}})
    assert cfg.imitation.expert_position_i == (0.5, 0.5, 2.0)
    assert SACConfig.from_dict(cfg.to_json()) == cfg


def test_sigterm_during_the_imitation_stops_at_once_and_a_resume_imitates_again(tmp_path):
    cfg = {**TINY, "recipe": "general", "total_env_steps": 9600, "eval_every_env_steps": 100_000,
           "validation": "paper", "imitation": {"demonstrator": "pid", "rounds": 2, "env_steps_per_round": 4000,
                                                "updates_per_round": 50, "critic_warmup_updates": 10},
           "buffer_size": 20_000}
    (tmp_path / "cfg.json").write_text(json.dumps(cfg))
    run = tmp_path / "run"
    args = UAV + ["train", "--run-dir", str(run), "--config", str(tmp_path / "cfg.json"), "--no-progress"]
    p = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)
    try:
        lines = []
        for line in p.stdout:  # the first round's line: the second round (the actor flying) has begun
            lines.append(line)
            if "imitation round 1/2" in line:
                break
        assert any("imitation round 1/2" in x for x in lines), "".join(lines)[-2000:]
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=20)  # without the check inside the imitation it ran on through both rounds
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    state = load_checkpoint(run / "checkpoint.pt")["run_state"]
    assert state["imitation_env_steps"] is None and 4000 <= state["env_steps"] < 8000
    r = subprocess.run(UAV + ["train", "--run-dir", str(run), "--config", str(tmp_path / "cfg.json"), "--resume",
                              "--no-progress"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "imitation round 2/2" in r.stdout + r.stderr
    state = load_checkpoint(run / "checkpoint.pt")["run_state"]
    assert state["imitation_env_steps"] is not None and state["env_steps"] >= 9600


def test_the_predictor_demonstrator_needs_the_history_observation_and_a_delay_it_can_predict():
    """'predictor_pid' labels from the sent actions of the 'history' layout; it is the
    observation PID behind the predictor, with the demonstrator's gains."""
    from firmware_bridge.pid_agents import PredictorPidAgent
    from policy.observation import OBSERVATION_LAYOUT
    from training.vec_env import VecArDrone

    with pytest.raises(ValueError, match="predictor_pid.*'history'"):
        SACConfig.from_dict({"recipe": "general", "imitation": {"demonstrator": "predictor_pid"}})
    with pytest.raises(ValueError, match="delay_steps"):
        SACConfig.from_dict({"recipe": "general", "observation": "history",
                             "imitation": {"demonstrator": "predictor_pid", "expert_delay_steps": 9}})
    cfg = SACConfig.from_dict({"recipe": "general", "observation": "history",
                               "imitation": {"demonstrator": "predictor_pid", "expert_delay_steps": 2}})
    assert SACConfig.from_dict(cfg.to_json()) == cfg
    vec = VecArDrone(2, seed=3, env_kwargs={"observation": "history"})
    labels = ExpertLabels(vec, cfg)
    assert isinstance(labels.agent, PredictorPidAgent) and labels.agent.delay_steps == 2
    assert labels.agent.base.gains.pos_p == cfg.imitation.demonstrator_gains().pos_p
    obs = vec.reset()
    obs[:, OBSERVATION_LAYOUT["previous_action"]] = 0.5  # an action in the pipe: the label moves
    assert np.array_equal(labels(obs), labels.agent.act(obs, vec.envs))
    assert not np.allclose(labels(obs), labels.agent.base.act(obs, vec.envs))


def test_the_delay_demonstrator_labels_each_vehicle_with_the_controller_for_its_own_delay():
    """'delay_pid' reads each episode's drawn delay and motor lag (the twin's privileged values,
    which the learner does not see): the observation PID with the fast gains where there is no
    delay and the motors are fast, with its own gains under a motor lag, and behind the
    predictor for the drawn delay otherwise."""
    from firmware_bridge.pid_agents import ObservationPidAgent, PredictorPidAgent
    from policy.observation import OBSERVATION_LAYOUT
    from training.trainer import make_training_envs
    from training.twin_env import PRIVILEGED_VALUES

    base = {"recipe": "general", "observation": "history", "simulator": "twin", "domain_randomization": "delay",
            "num_envs": 4, "imitation": {"demonstrator": "delay_pid", "expert_fast_gains": {"att_p": [10, 10, 3]}}}
    with pytest.raises(ValueError, match="needs simulator 'twin'"):
        SACConfig.from_dict({**base, "simulator": "jsbsim"})
    with pytest.raises(ValueError, match="delay_pid.*'history'"):
        SACConfig.from_dict({**base, "observation": "general"})
    with pytest.raises(ValueError, match="predicts up to 5 steps of delay"):
        SACConfig.from_dict({**base, "domain_randomization_ranges": {"action_delay_steps": [0, 6]}})
    with pytest.raises(ValueError, match="expert_fast_gains att_p must be 3"):
        SACConfig.from_dict({**base, "imitation": {"demonstrator": "delay_pid", "expert_fast_gains": {"att_p": 1}}})
    cfg = SACConfig.from_dict(base)
    assert SACConfig.from_dict(cfg.to_json()) == cfg
    vec = make_training_envs(cfg, seed=5)
    labels = ExpertLabels(vec, cfg)
    obs = vec.reset()
    obs[:, OBSERVATION_LAYOUT["previous_action"]] = 0.5  # an action in the pipe: a predictor's label moves
    obs[:, OBSERVATION_LAYOUT["action_history"]] = -0.3
    delay, lag = PRIVILEGED_VALUES.index("action_delay_steps"), PRIVILEGED_VALUES.index("motor_time_constant_s")
    vec.privileged[:, delay] = (0, 0, 1, 2)
    vec.privileged[:, lag] = (0.0, 0.05, 0.0, 0.0)
    im = cfg.imitation
    plain = ObservationPidAgent(im.demonstrator_gains(), im.expert_position_i, im.expert_collective_i)
    fast = ObservationPidAgent(im.demonstrator_gains(fast=True), im.expert_position_i, im.expert_collective_i)
    assert fast.gains.att_p == (10.0, 10.0, 3.0) and plain.gains.att_p != fast.gains.att_p
    expected = [fast.action(obs[0]), plain.action(obs[1]), PredictorPidAgent(1, plain).action(obs[2]),
                PredictorPidAgent(2, plain).action(obs[3])]
    got = labels(obs)
    for i, want in enumerate(expected):
        assert np.allclose(got[i], want, atol=1e-6), i
    others = [plain.action(obs[0]), fast.action(obs[1]), plain.action(obs[2]),
              PredictorPidAgent(1, plain).action(obs[3])]
    for i, wrong in enumerate(others):
        assert not np.allclose(got[i], wrong, atol=1e-4), i


def test_the_delay_demonstrator_can_label_the_flip_back_without_its_predictor():
    """``expert_flip_without_predictor``: a vehicle turned over is labelled by the observation PID
    whatever its drawn delay (upright ones still by their predictor); without it, by the predictor."""
    from firmware_bridge.pid_agents import ObservationPidAgent, PredictorPidAgent
    from policy.observation import OBSERVATION_LAYOUT
    from training.trainer import make_training_envs
    from training.twin_env import PRIVILEGED_VALUES

    got = {}
    for flag in (False, True):
        cfg = SACConfig.from_dict({"recipe": "general", "observation": "history", "simulator": "twin",
                                   "domain_randomization": "delay", "num_envs": 2,
                                   "imitation": {"demonstrator": "delay_pid", "expert_flip_without_predictor": flag}})
        vec = make_training_envs(cfg, seed=5)
        obs = vec.reset()
        obs[:, OBSERVATION_LAYOUT["previous_action"]] = 0.5
        obs[:, OBSERVATION_LAYOUT["action_history"]] = -0.3
        obs[0, OBSERVATION_LAYOUT["rotation_matrix"]] = (1, 0, 0, 0, -1, 0, 0, 0, -1)  # rolled 180 degrees
        vec.privileged[:, PRIVILEGED_VALUES.index("action_delay_steps")] = 2
        im = cfg.imitation
        plain = ObservationPidAgent(im.demonstrator_gains(), im.expert_position_i, im.expert_collective_i)
        predictor = PredictorPidAgent(2, plain)
        got[flag] = ExpertLabels(vec, cfg)(obs)
        assert np.allclose(got[flag][1], predictor.action(obs[1]), atol=1e-6)  # upright: its predictor
        want, other = (plain, predictor) if flag else (predictor, plain)
        assert np.allclose(got[flag][0], want.action(obs[0]), atol=1e-6)
        assert not np.allclose(got[flag][0], other.action(obs[0]), atol=1e-4)
