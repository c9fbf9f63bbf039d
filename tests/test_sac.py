"""SAC smoke tests (CI never runs a full training): buffer, losses, checkpoints, resume, errors."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import signal
import subprocess

import numpy as np
import pytest
import torch

from policy.actor import NumpyActor, load_actor
from tests.sitl import ROOT, UAV, wait_until
from training.sac import SAC, ReplayBuffer
from training.sac_config import RECIPES, SACConfig
from training.sac_fast import FastSAC, make_agent, twin_q_gradients, views_of
from training.trainer import load_checkpoint, train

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


def test_layer_norm_critics_normalise_each_hidden_layer_on_both_updates():
    """RLPD's critics: scaling a layer's weights and biases leaves a LayerNorm critic unchanged
    (not one without it); the paper variant's V has none, so it refuses there; both updates
    (the fast path's and autograd's) build them, target included."""
    from training.sac import EnsembleMLP

    torch.manual_seed(0)
    x = torch.randn(64, 26)
    for layer_norm in (True, False):
        q = EnsembleMLP(2, 26, (32, 32), layer_norm=layer_norm)
        before = q(x).detach().clone()
        with torch.no_grad():
            q.weights[1].mul_(7.0)
            q.biases[1].mul_(7.0)
        assert torch.allclose(q(x), before, atol=1e-4) == layer_norm
    with pytest.raises(ValueError, match="critic_layer_norm needs variant 'twin_q'"):
        SACConfig.from_dict({**TINY, "critic_layer_norm": True, "variant": "paper", "manual_gradients": False})
    for manual in (True, False):
        agent = make_agent(SACConfig.from_dict({**TINY, "critic_layer_norm": True, "manual_gradients": manual}))
        assert isinstance(agent, FastSAC) == manual and agent.q.layer_norm and agent.q_target.layer_norm


@pytest.mark.parametrize("variant, manual, layer_norm", [("twin_q", True, False), ("twin_q", False, False),
                                                         ("twin_q", False, True), ("twin_q", True, True),
                                                         ("paper", False, False)])
def test_updates_are_finite_and_move_the_networks(variant, manual, layer_norm):
    cfg = SACConfig.from_dict({**TINY, "variant": variant, "manual_gradients": manual, "critic_layer_norm": layer_norm})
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
    # how long the resumed process may run is not the run's config: a run stopped by its limit gets more
    (tmp_path / "more_time.json").write_text(json.dumps({**cfg, "max_wallclock_s": 3600.0}))
    r = subprocess.run(UAV + ["train", "--run-dir", str(run), "--config", str(tmp_path / "more_time.json"), "--resume",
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
    assert r.stdout.split() == ["46", "(4,)", "22", "(4,)", "False", "False"]
    meta = json.loads((ROOT / "policy" / "weights" / "sac_ardrone.json").read_text())
    assert meta["config"]["seed"] == 1 and meta["eval"]["survived"] == 216
    meta = json.loads((ROOT / "policy" / "weights" / "general" / "sac_ardrone.json").read_text())
    assert meta["config"]["recipe"] == "general" and meta["config"]["seed"] == 3 and meta["eval"]["survived"] == 216


@pytest.mark.parametrize("autotune,critic,actor,bc_weight,privileged,layer_norm,radius,floor", [
    (True, [48, 40], [24, 16], 0.0, False, False, 0, 0), (False, [48, 40], [24, 16], 0.0, False, False, 0, 0),
    (True, [32, 32, 24], [16, 16, 8], 0.0, False, False, 0, 0), (True, [48, 40], [24, 16], 0.7, False, False, 0, 0),
    (True, [48, 40], [24, 16], 0.7, True, False, 0, 0), (True, [48, 40], [24, 16], 0.0, False, True, 0, 0),
    (True, [32, 32, 24], [16, 16, 8], 0.7, True, True, 0, 0), (True, [48, 40], [24, 16], 5.0, True, True, 1.5, 0),
    (True, [48, 40], [24, 16], 5.0, True, True, 1.5, 0.3)])
def test_hand_written_gradients_equal_autograd_of_the_loss(autotune, critic, actor, bc_weight, privileged, layer_norm,
                                                           radius, floor):
    """The fast path's gradients are those of the readable loss (``SAC.loss``), the
    behaviour-cloning anchor (also gated by the distance to the target), the asymmetric critic
    (privileged columns) and LayerNorm critics included."""
    cfg = SACConfig.from_dict({**TINY, "critic_hidden": critic, "actor_hidden": actor, "autotune_alpha": autotune,
                               "critic_layer_norm": layer_norm, "anchor_radius_m": radius, "anchor_floor": floor,
                               **({"privileged_critic": True, "simulator": "twin"} if privileged else {})})
    agent = FastSAC(cfg)
    agent.bc_weight = bc_weight
    width = cfg.critic_observation_size()
    assert agent.actor_inputs == 22 and width == (22 + 14 if privileged else 22)
    buf = ReplayBuffer(400, width)
    rng = np.random.default_rng(3)
    n = 400
    buf.add(rng.normal(size=(n, width)).astype(np.float32), rng.uniform(-1, 1, (n, 4)).astype(np.float32),
            rng.normal(size=n).astype(np.float32), rng.normal(size=(n, width)).astype(np.float32),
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


def test_the_anchor_gate_is_whole_at_the_target_and_fades_with_the_distance():
    from training.sac import anchor_gate

    obs = torch.zeros(4, 22)
    obs[:, :3] = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0, -0.06, 0.08], [0, 0, 1.0]])  # 0, 0.1, 0.1, 1 m off
    gate = anchor_gate(obs, 0.1)
    assert torch.allclose(gate, torch.tensor([1.0, math.exp(-1), math.exp(-1), math.exp(-100)]))
    with pytest.raises(ValueError, match="anchor_radius_m must be >= 0"):
        SACConfig.from_dict({**TINY, "anchor_radius_m": -0.1})
    floored = anchor_gate(obs, 0.1, 0.3)  # a share stays far off: 0.3 + 0.7 exp(-(d / r)^2)
    assert torch.allclose(floored, 0.3 + 0.7 * gate)
    assert float(floored[0]) == 1.0 and float(floored[3]) == pytest.approx(0.3)
    for bad in ({"anchor_floor": 0.3}, {"anchor_radius_m": 0.1, "anchor_floor": 1.0},
                {"anchor_radius_m": 0.1, "anchor_floor": -0.1}):
        with pytest.raises(ValueError, match="anchor_floor must be in"):
            SACConfig.from_dict({**TINY, **bad})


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


@pytest.mark.parametrize("frozen, layer_norm", [(False, False), (True, False), (False, True)])
def test_the_fast_path_trains_as_the_autograd_update(frozen, layer_norm):
    """``manual_gradients`` picks the agent: FastSAC (hand-written gradient, flat Adam) and SAC
    (autograd of ``SAC.loss``, torch.optim.Adam), from the same initial networks and on the same
    minibatches and noise, end ten updates at the same actor, critics, targets and temperature;
    with the actor frozen (the critic warm-up) both leave the actor and temperature where they were."""
    cfg = SACConfig.from_dict({**TINY, "critic_layer_norm": layer_norm})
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


@pytest.mark.parametrize("manual", [True, False])
def test_residual_sac_starts_as_its_base_keeps_it_and_trains_only_the_branch(manual):
    """residual_base (issue #23): the actor flies the base policy's actions at the start (its
    observation a prefix of the actor's), SAC's updates leave every base entry as it was and move
    the branch, and the trained actor is one plain network (it saves, loads and exports as any)."""
    from policy.actor import load_actor

    base = load_actor("clone")
    cfg = SACConfig.from_dict({**TINY, "simulator": "twin", "observation": "history", "residual_base": "clone",
                               "manual_gradients": manual})
    agent = make_agent(cfg)
    obs = np.random.default_rng(0).normal(size=(64, 46)).astype(np.float32)
    start = agent.numpy_actor()
    assert np.abs(start.act_batch(obs) - base.act_batch(obs[:, :30])).max() < 1e-5
    before = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    buf = ReplayBuffer(256, 46)
    rng = np.random.default_rng(1)
    buf.add(obs.repeat(4, 0), rng.uniform(-1, 1, (256, 4)).astype(np.float32), rng.normal(size=256).astype(np.float32),
            obs.repeat(4, 0), np.zeros(256, bool))
    for _ in range(20):
        agent.update(buf.sample(64, torch.Generator().manual_seed(0)))
    after = agent.actor.state_dict()
    moved = 0
    for name, keep in agent.trainable.items():
        assert torch.equal(after[name][~keep], before[name][~keep]), name  # the base and its zeros as they were
        moved += int((after[name][keep] != before[name][keep]).sum())
    assert moved > 1000
    trained = agent.numpy_actor()
    assert [w.shape for w, _ in trained.layers] == [(46, 256 + 16), (256 + 16, 256 + 16), (256 + 16, 4)]
    assert np.abs(trained.act_batch(obs) - base.act_batch(obs[:, :30])).max() > 1e-4  # the branch acts
    with pytest.raises(ValueError, match="residual_base has 2 hidden layers"):
        SACConfig.from_dict({**TINY, "actor_hidden": [16], "observation": "history", "residual_base": "clone"})
    with pytest.raises(ValueError, match="not a prefix"):
        SACConfig.from_dict({**TINY, "observation": "paper", "residual_base": "clone"})
    with pytest.raises(ValueError, match="residual_base: policy not found"):
        SACConfig.from_dict({**TINY, "residual_base": "/nonexistent.npz"})


def test_each_saved_actor_says_what_trained_it(tmp_path):
    """Issue #23 item 6: a run's saved actor records its imitation and SAC env steps and says in one
    line what trained it (the companion prints it, the demo's JSON carries it); the shipped default
    says it is residual SAC on the yaw-step oracle clone and names the clone's DAgger ('oracle' and
    'delay' the same of theirs), the clones say they have no SAC step, the paper's policy SAC from scratch;
    the run's last actor is saved beside its best."""
    from policy.actor import load_actor
    from training.trainer import train, trained_by

    state = train(SACConfig.from_dict({**TINY, "simulator": "twin"}), tmp_path, progress=False, log_fn=lambda m: None)
    saved = load_actor(str(tmp_path / "best_actor.npz"))
    assert saved.metadata["imitation_env_steps"] == 0 and saved.metadata["sac_env_steps"] == saved.metadata["env_steps"]
    assert saved.trained_by == f"SAC from scratch, {saved.metadata['env_steps']} env steps" and state.env_steps == 1600
    last = load_actor(str(tmp_path / "final_actor.npz"))
    assert last.metadata["env_steps"] == 1600 and last.trained_by == "SAC from scratch, 1600 env steps"
    assert last.metadata["eval"] == state.last_eval  # the last evaluation ran at the last step
    from training.trainer import final_actor

    again = final_actor(tmp_path)  # the same actor read off the checkpoint
    assert all(np.array_equal(w1, w2) for (w1, _), (w2, _) in zip(again.layers, last.layers, strict=True))
    general = SACConfig.from_dict({"recipe": "general"})
    assert trained_by(general, 320_000, 0).endswith("from the observation_pid demonstrator, no SAC step")
    assert trained_by(general, 320_000, 80_000).endswith("then SAC for 80000 env steps")
    residual = SACConfig.from_dict({**TINY, "observation": "history", "residual_base": "clone", "residual_anchor": 5})
    assert trained_by(residual, 0, 1600) == (
        "residual SAC on the frozen 'clone' (DAgger (8 rounds, 320000 env steps) from the observation_pid "
        "demonstrator, no SAC step), 1600 env steps (anchor 5)")
    assert load_actor("default").trained_by == load_actor("oracle_path").trained_by == (
        "residual SAC on the frozen 'oracle_path_clone' (DAgger on the oracle's sampling planner "
        "(training.oracle_clone: 5 rounds from 'delay_clone', then 1 with 512 yaw steps a round labelled by the "
        "best classical controller, then 2 with 512 yaw steps and 1024 moving-target flights a round labelled by "
        "the best classical controller, 1433600 labels), no SAC step), 120000 env steps (anchor 10)")
    assert load_actor("oracle_yaw").trained_by == (
        "residual SAC on the frozen 'oracle_yaw_clone' (DAgger on the oracle's sampling planner "
        "(training.oracle_clone: 5 rounds from 'delay_clone', then 1 with 512 yaw steps a round labelled by the "
        "best classical controller, 629760 labels), no SAC step), 120000 env steps (anchor 10)")
    assert load_actor("delay").trained_by == (
        "residual SAC on the frozen 'delay_clone' (DAgger (8 rounds, 320000 env steps) from the delay_pid "
        "demonstrator, no SAC step), 200000 env steps (anchor 10)")
    assert load_actor("oracle").trained_by == (
        "residual SAC on the frozen 'oracle_clone' (DAgger on the oracle's sampling planner (training.oracle_clone: "
        "5 rounds from 'delay_clone', 473600 labels), no SAC step), 120000 env steps (anchor 10)")
    for clone in ("clone", "delay_clone", "oracle_clone", "oracle_yaw_clone", "oracle_path_clone"):
        assert "no SAC step" in load_actor(clone).trained_by
    assert load_actor("paper").trained_by.startswith("SAC from scratch")


def test_every_shipped_policy_loads_says_what_trained_it_and_reads_its_layout():
    """Each name of policy.actor.SHIPPED (the companion's and `uav eval`'s --policy): its file loads,
    says what trained it, reads its observation layout's size and acts in [-1, 1]."""
    from policy.actor import SHIPPED
    from policy.observation import OBSERVATION_SIZES

    for name in SHIPPED:
        actor = load_actor(name)
        assert actor.trained_by, name
        size = OBSERVATION_SIZES[actor.observation]
        assert actor.layers[0][0].shape[0] == size, name
        obs = np.random.default_rng(0).normal(size=(8, size)).astype(np.float32)
        assert np.all(np.abs(actor.act_batch(obs)) <= 1.0), name
