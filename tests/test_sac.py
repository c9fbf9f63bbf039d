"""SAC smoke tests (CI never runs a full training): buffer, losses, checkpoints, resume, errors."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess

import numpy as np
import pytest
import torch

from policy.actor import NumpyActor, load_actor
from tests.sitl import ROOT, UAV, wait_until
from training.imitation import ExpertLabels, imitate_expert
from training.sac import SAC, ReplayBuffer
from training.sac_config import RECIPES, SACConfig
from training.sac_fast import FastSAC, make_agent, twin_q_gradients, views_of
from training.trainer import RunState, load_checkpoint, train

TINY = {"total_env_steps": 1600, "learning_starts": 800, "num_envs": 8, "batch_size": 64,
        "critic_hidden": [32, 32], "actor_hidden": [16, 16], "eval_every_env_steps": 800,
        "checkpoint_every_env_steps": 800, "buffer_size": 5000, "compile": False}


def test_config_refuses_unknown_fields_and_names_the_valid_ones():
    with pytest.raises(ValueError, match="unknown config field.*learning_rate"):
        SACConfig.from_dict({"learning_rate": 1e-3})
    with pytest.raises(ValueError, match="variant"):
        SACConfig.from_dict({"variant": "ddpg"})
    assert RECIPES["paper"].batch_size == 4000 and RECIPES["paper"].variant == "paper"
    assert RECIPES["paper"].actor_lr == 1e-4 and not RECIPES["paper"].autotune_alpha


def test_reward_weights_and_randomisation_ranges_are_config_fields_a_sweep_can_search():
    from training.perturbations import DR_PRESETS

    ranges = {"wind_force_n": [0.0, 0.5], "action_delay_steps": [0, 2]}
    cfg = SACConfig.from_dict({"reward_distance": 2, "reward_rates": 0.5, "domain_randomization": "general",
                               "domain_randomization_ranges": ranges})
    w = cfg.reward_weights()
    assert (w.distance, w.rates, w.precision_bonus) == (2.0, 0.5, 0.5)
    dr = cfg.domain_randomization_config()
    assert dr.wind_force_n == (0.0, 0.5) and dr.action_delay_steps == (0, 2)
    assert dr.mass_scale == DR_PRESETS["general"].mass_scale and dr.probability == 0.5  # the rest: the preset's
    over_none = SACConfig.from_dict({"domain_randomization_ranges": {"mass_scale": [0.9, 1.1]}})
    dr = over_none.domain_randomization_config()
    assert dr.mass_scale == (0.9, 1.1) and dr.probability == 1.0 and dr.wind_force_n == (0.0, 0.0)
    assert SACConfig().domain_randomization_config() is None and SACConfig().reward_weights() == \
        __import__("training.rewards", fromlist=["RewardWeights"]).RewardWeights()
    for bad, message in (({"reward_distance": -1}, "reward weight distance"),
                         ({"reward_precision_scale_m": 0}, "precision_scale_m"),
                         ({"domain_randomization_ranges": {"wind": [0, 1]}}, "unknown domain randomisation field"),
                         ({"domain_randomization_ranges": {"wind_force_n": [1, 0]}}, "wind_force_n"),
                         ({"domain_randomization_ranges": [1, 2]}, "must be an object")):
        with pytest.raises(ValueError, match=message):
            SACConfig.from_dict(bad)


@pytest.mark.parametrize("variant, manual", [("twin_q", True), ("twin_q", False), ("paper", False)])
def test_updates_are_finite_and_move_the_networks(variant, manual):
    cfg = SACConfig.from_dict({**TINY, "variant": variant, "manual_gradients": manual})
    agent = make_agent(cfg)
    assert isinstance(agent, FastSAC) == manual
    buf = ReplayBuffer(1000)
    rng = np.random.default_rng(0)
    n = 500
    buf.add(rng.normal(size=(n, 22)).astype(np.float32), rng.uniform(-1, 1, (n, 4)).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.normal(size=(n, 22)).astype(np.float32), np.zeros(n, bool))
    assert buf.size == 500
    before = [p.detach().clone() for p in agent.actor.parameters()]
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        out = agent.update(buf.sample(cfg.batch_size, gen))
    assert all(np.isfinite(float(v)) for v in out.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.actor.parameters(), strict=True))


def test_short_training_fills_buffer_writes_artifacts_and_round_trips(tmp_path):
    cfg = SACConfig.from_dict(TINY)
    state = train(cfg, tmp_path, progress=False)
    assert state.env_steps >= cfg.total_env_steps
    for name in ("config.json", "metrics.csv", "learning_curve.png", "checkpoint.pt", "best_actor.npz"):
        assert (tmp_path / name).exists(), name
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert len(rows) == 2 and all(np.isfinite(float(r["critic_loss"])) for r in rows)
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")
    assert len(ckpt["buffer"]["rew"]) == cfg.total_env_steps
    agent = make_agent(SACConfig.from_dict(ckpt["config"]))
    agent.load(ckpt["agent"])
    for a, b in zip(agent.actor.state_dict().values(), ckpt["agent"]["actor"].values(), strict=True):
        assert torch.equal(a, b)
    # the checkpoint and the exported weights give the same actions, without the training code
    obs = np.random.default_rng(1).normal(size=(5, 22)).astype(np.float32)
    a_ckpt = load_actor(tmp_path / "checkpoint.pt").act_batch(obs)
    with torch.no_grad():
        a_torch = torch.tanh(agent.actor(torch.from_numpy(obs))[0]).numpy()
    assert np.allclose(a_ckpt, a_torch, atol=1e-6)


def test_envelope_validation_flies_its_own_envelope_starts_and_counts_their_survivors():
    from training.evaluate import envelope_specs
    from training.trainer import VALIDATION_ENVELOPE_SEED, VALIDATION_ENVELOPE_STARTS, evaluate_actor, validation_score

    # not the starts `uav eval envelope` judges (seed 0): a checkpoint is not chosen on its test set
    ours = envelope_specs(VALIDATION_ENVELOPE_STARTS, VALIDATION_ENVELOPE_SEED)
    judged = envelope_specs(1000, 0)
    assert not any(np.allclose(a.start.position_ned_m, b.start.position_ned_m) for a in ours[:20]
                   for b in judged)
    actor = SAC(SACConfig.from_dict({**TINY, "observation": "general"})).numpy_actor()
    ev = evaluate_actor(actor, validation="envelope")
    assert ev["episodes"] == 216 and 0 <= ev["envelope_survived"] <= VALIDATION_ENVELOPE_STARTS
    assert "perturbed_survived" in ev and np.isfinite(ev["envelope_mean_distance_m"])
    less = dict(ev, envelope_survived=ev["envelope_survived"] - 1)
    assert validation_score(ev) > validation_score(less)  # an envelope survivor counts


def test_same_seed_reproduces_a_run(tmp_path):
    cfg = SACConfig.from_dict({**TINY, "total_env_steps": 1200, "eval_every_env_steps": 10_000})
    train(cfg, tmp_path / "a", progress=False)
    train(cfg, tmp_path / "b", progress=False)
    wa = load_checkpoint(tmp_path / "a" / "checkpoint.pt")["agent"]["actor"]
    wb = load_checkpoint(tmp_path / "b" / "checkpoint.pt")["agent"]["actor"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_resume_continues_after_sigkill(tmp_path):
    cfg = {**TINY, "total_env_steps": 4000, "checkpoint_every_env_steps": 400, "eval_every_env_steps": 100_000}
    (tmp_path / "cfg.json").write_text(json.dumps(cfg))
    run = tmp_path / "run"
    p = subprocess.Popen(UAV + ["train", "--run-dir", str(run), "--config", str(tmp_path / "cfg.json"),
                                "--no-progress"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    def checkpointed_steps() -> int:  # 0 until a checkpoint is there and readable
        try:
            return load_checkpoint(run / "checkpoint.pt")["run_state"]["env_steps"]
        except (FileNotFoundError, ValueError):
            return 0

    try:  # killed once a checkpoint past the first is written: mid-run, with a buffer to restore
        wait_until(lambda: checkpointed_steps() >= 800, 240, "a second checkpoint", poll_s=0.1)
    finally:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
    killed_at = checkpointed_steps()
    assert 0 < killed_at < 4000
    # a resume that would change the run is refused, naming what differs; nothing is trained
    r = subprocess.run(UAV + ["train", "--run-dir", str(run), "--resume", "--seed", "7", "--no-progress"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "seed: 7 != 1" in r.stderr, r.stderr
    assert load_checkpoint(run / "checkpoint.pt")["run_state"]["env_steps"] == killed_at
    r = subprocess.run(UAV + ["train", "--run-dir", str(run), "--config", str(tmp_path / "cfg.json"), "--resume",
                              "--no-progress"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    final = load_checkpoint(run / "checkpoint.pt")
    assert final["run_state"]["env_steps"] >= 4000
    assert len(final["buffer"]["rew"]) >= final["run_state"]["env_steps"] - cfg["num_envs"]


def test_bad_checkpoints_and_policies_are_clear_errors(tmp_path):
    r = subprocess.run(UAV + ["train", "--run-dir", str(tmp_path / "none"), "--resume"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no run to resume" in r.stderr
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        load_checkpoint(bad)
    with pytest.raises(ValueError, match="corrupt"):
        load_actor(bad)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(ValueError, match="corrupt"):
        load_actor(junk)
    with pytest.raises(FileNotFoundError):
        load_actor(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="observation values"):
        NumpyActor([(np.zeros((25, 8)), np.zeros(8)), (np.zeros((8, 4)), np.zeros(4))])
    r = subprocess.run(UAV + ["train", "--config", str(tmp_path / "nope.json")], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "cannot read config" in r.stderr
    (tmp_path / "unk.json").write_text('{"lr": 1}')
    r = subprocess.run(UAV + ["train", "--config", str(tmp_path / "unk.json")], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "unknown config field" in r.stderr


def test_shipped_policy_loads_without_the_training_code():
    code = ("import sys; from policy.actor import load_actor; import numpy as np\n"
            "for name in ('default', 'paper'):\n"
            "    a = load_actor(name); print(a.obs_size, a.act(np.zeros(a.obs_size, np.float32)).shape)\n"
            "print('training' in sys.modules, 'torch' in sys.modules)")
    r = subprocess.run([UAV[0], "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["30", "(4,)", "22", "(4,)", "False", "False"]
    meta = json.loads((ROOT / "policy" / "weights" / "sac_ardrone.json").read_text())
    assert meta["config"]["seed"] == 1 and meta["eval"]["survived"] == 216
    meta = json.loads((ROOT / "policy" / "weights" / "general" / "sac_ardrone.json").read_text())
    assert meta["config"]["recipe"] == "general" and meta["config"]["seed"] == 3 and meta["eval"]["survived"] == 216


@pytest.mark.parametrize("autotune,critic,actor,bc_weight", [(True, [48, 40], [24, 16], 0.0),
                                                             (False, [48, 40], [24, 16], 0.0),
                                                             (True, [32, 32, 24], [16, 16, 8], 0.0),
                                                             (True, [48, 40], [24, 16], 0.7)])
def test_hand_written_gradients_equal_autograd_of_the_loss(autotune, critic, actor, bc_weight):
    """The fast path's gradients are those of the readable loss (``SAC.loss``), the
    behaviour-cloning anchor included."""
    cfg = SACConfig.from_dict({**TINY, "critic_hidden": critic, "actor_hidden": actor, "autotune_alpha": autotune})
    agent = FastSAC(cfg)
    agent.bc_weight = bc_weight
    buf = ReplayBuffer(400)
    rng = np.random.default_rng(3)
    n = 400
    buf.add(rng.normal(size=(n, 22)).astype(np.float32), rng.uniform(-1, 1, (n, 4)).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.normal(size=(n, 22)).astype(np.float32),
            rng.uniform(size=n) < 0.2, rng.uniform(-1, 1, (n, 4)).astype(np.float32))
    batch = buf.sample(128, torch.Generator().manual_seed(0))
    noise = torch.randn(256, 4)
    loss, ref_stats = agent.loss(batch, noise)
    wrt = [p for p in agent.trained if p.requires_grad]
    reference = dict(zip(wrt, torch.autograd.grad(loss, wrt), strict=True))
    with torch.no_grad():
        flat, *stats = agent.hand_gradients(batch, noise)
    grads = dict(zip(agent.trained, views_of(flat, agent.trained), strict=True))
    for p, g in reference.items():
        assert torch.allclose(grads[p], g, rtol=1e-4, atol=1e-6 * float(g.abs().max() + 1e-3)), p.shape
    for k, v in zip(("critic_loss", "actor_loss", "entropy"), stats, strict=True):
        assert torch.allclose(v, ref_stats[k], rtol=1e-5), k


def test_compiled_gradients_equal_eager_ones():
    cfg = SACConfig.from_dict({**TINY, "critic_hidden": [64, 64, 64], "batch_size": 256})
    eager = FastSAC(cfg)
    compiled = FastSAC(dataclasses.replace(cfg, compile=True))
    compiled.load(eager.state())
    buf = ReplayBuffer(1000)
    rng = np.random.default_rng(5)
    buf.add(rng.normal(size=(1000, 22)).astype(np.float32), rng.uniform(-1, 1, (1000, 4)).astype(np.float32),
            rng.normal(size=1000).astype(np.float32), rng.normal(size=(1000, 22)).astype(np.float32),
            rng.uniform(size=1000) < 0.1)
    batch = buf.sample(256, torch.Generator().manual_seed(1))
    noise = torch.randn(512, 4)
    with torch.no_grad():
        a, *_ = eager.hand_gradients(batch, noise)
        b, *_ = compiled.hand_gradients(batch, noise)
    assert compiled._gradients is not twin_q_gradients  # really compiled (a C++ toolchain is present)
    assert torch.allclose(a, b, rtol=1e-4, atol=1e-6 * float(a.abs().max()))


@pytest.mark.parametrize("frozen", [False, True])
def test_the_fast_path_trains_as_the_autograd_update(frozen):
    """``manual_gradients`` picks the agent: FastSAC (hand-written gradient, flat Adam) and SAC
    (autograd of ``SAC.loss``, torch.optim.Adam), from the same initial networks and on the same
    minibatches and noise, end ten updates at the same actor, critics, targets and temperature;
    with the actor frozen (the critic warm-up) both leave the actor and temperature where they were."""
    cfg = SACConfig.from_dict(TINY)
    buf = ReplayBuffer(500)
    rng = np.random.default_rng(4)
    buf.add(rng.normal(size=(500, 22)).astype(np.float32), rng.uniform(-1, 1, (500, 4)).astype(np.float32),
            rng.normal(size=500).astype(np.float32), rng.normal(size=(500, 22)).astype(np.float32),
            np.zeros(500, bool), rng.uniform(-1, 1, (500, 4)).astype(np.float32))

    def weights(agent) -> torch.Tensor:
        st = agent.state()
        parts = [*st["actor"].values(), *st["q"].values(), *st["q_target"].values(), st["log_alpha"]]
        return torch.cat([t.reshape(-1) for t in parts])

    runs = []
    for manual in (True, False):
        torch.manual_seed(7)
        agent = make_agent(dataclasses.replace(cfg, manual_gradients=manual))
        assert isinstance(agent, FastSAC) == manual
        initial = weights(agent)
        agent.bc_weight, agent.actor_frozen = 0.5, frozen
        gen = torch.Generator().manual_seed(0)
        for _ in range(10):
            agent.update(buf.sample(cfg.batch_size, gen))
        runs.append((initial, weights(agent), agent))
    (init_fast, fast, agent), (init_auto, auto, _) = runs
    assert torch.equal(init_fast, init_auto)
    assert torch.allclose(fast, auto, atol=1e-5), float((fast - auto).abs().max())
    n_actor = sum(p.numel() for p in agent.actor.parameters())
    moved = (fast - init_fast).abs()
    assert moved[n_actor:].max() > 1e-3  # the critics learn either way
    assert (moved[:n_actor].max() > 1e-3) != frozen and (moved[-1] > 0) != frozen


def test_flat_adam_matches_torch_adam():
    from training.sac_fast import FlatAdam, flatten_into_one

    torch.manual_seed(0)
    a = [torch.randn(5, 3), torch.randn(7)]
    b = [t.clone().requires_grad_(True) for t in a]
    flat = flatten_into_one(a)
    lr = torch.cat([torch.full((15,), 1e-2), torch.full((7,), 3e-3)])
    ours = FlatAdam(flat, lr)
    ref = torch.optim.Adam([{"params": [b[0]], "lr": 1e-2}, {"params": [b[1]], "lr": 3e-3}])
    for _ in range(25):
        grads = [torch.randn(5, 3), torch.randn(7)]
        ours.grad.copy_(torch.cat([g.reshape(-1) for g in grads]))
        ours.step()
        for p, g in zip(b, grads, strict=True):
            p.grad = g
        ref.step()
    assert torch.allclose(a[0], b[0].detach(), atol=1e-6) and torch.allclose(a[1], b[1].detach(), atol=1e-6)
    assert a[0].data_ptr() == flat.data_ptr()  # the tensors live in the flat one


def test_the_paper_variant_fits_its_value_and_moves_its_target_by_tau():
    """V1 SAC: on a one-state problem (reward 1, never done) V learns toward the soft value and
    the target V follows by exactly tau per update (Haarnoja et al. 2018, v1)."""
    cfg = SACConfig.from_dict({**TINY, "variant": "paper", "gamma": 0.5, "tau": 0.01, "critic_lr": 3e-3,
                               "autotune_alpha": False, "alpha": 0.01})
    agent = make_agent(cfg)
    assert type(agent) is SAC
    n = 256
    obs = np.zeros((n, 22), dtype=np.float32)
    buf = ReplayBuffer(n)
    buf.add(obs, np.zeros((n, 4), np.float32), np.ones(n, np.float32), obs, np.zeros(n, bool))
    gen = torch.Generator().manual_seed(0)
    losses = []
    for k in range(400):
        before_v = [p.detach().clone() for p in agent.v.parameters()]
        before_t = [p.detach().clone() for p in agent.v_target.parameters()]
        losses.append(float(agent.update(buf.sample(64, gen))["critic_loss"]))
        if k == 0:  # polyak: target <- tau * online(after the step) + (1 - tau) * target
            for t0, t1, v1 in zip(before_t, agent.v_target.parameters(), agent.v.parameters(), strict=True):
                assert torch.allclose(t1, (1 - cfg.tau) * t0 + cfg.tau * v1.detach(), atol=1e-7)
            assert any(not torch.equal(a, b) for a, b in zip(before_v, agent.v.parameters(), strict=True))
    assert np.mean(losses[-20:]) < 0.2 * np.mean(losses[:20])
    v = float(agent.v(torch.zeros(1, 22))[0, 0])
    assert 0.3 < v < 2.5  # on its way to r / (1 - gamma) = 2 (the entropy term is small at alpha 0.01)


def test_the_buffer_keeps_the_expert_labels_through_a_checkpoint_and_reads_old_ones():
    rng = np.random.default_rng(8)
    n = 50
    obs, act = rng.normal(size=(n, 22)).astype(np.float32), rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    expert = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    buf = ReplayBuffer(100)
    buf.add(obs, act, np.ones(n, np.float32), obs, np.zeros(n, bool), expert)
    buf.add(obs[:5], act[:5], np.ones(5, np.float32), obs[:5], np.zeros(5, bool))  # no labels: zeros
    again = ReplayBuffer(100)
    again.load(buf.state())
    assert torch.equal(again.rows, buf.rows)
    assert np.allclose(again.state()["expert"][:n].numpy(), expert) and not again.state()["expert"][n:].any()
    old = {k: v for k, v in buf.state().items() if k != "expert"}  # a checkpoint from before labels
    again.load(old)
    assert again.size == n + 5 and not again.state()["expert"].any()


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
