"""The oracle (training.oracle_mpc: sampling MPC on copies of the twin's vehicles) and its DAgger
(training.oracle_clone, which trained the start of the shipped 'oracle'), which docs/results.md
quotes: each run as a module, as the docs say, on a few starts with little compute."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from training.oracle_clone import Clone, init_from

HISTORY = Path(__file__).resolve().parents[1] / "docs" / "history"


def _script(module: str, *args: str) -> list[dict]:
    out = subprocess.run([sys.executable, "-m", f"training.{module}", *args], capture_output=True, text=True,
                         timeout=600, check=True)
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def test_the_oracles_replay_flies_the_best_classical_controllers_flight_back():
    (run,) = _script("oracle_mpc", "--replay", "--starts", "4")
    assert run["oracle"] == run["best_classical"]  # every figure, to the last digit
    assert run["oracle"]["survived"] == 4


def test_the_oracle_flies_closer_than_the_flight_it_starts_from():
    """Its plan starts as the best classical controller's flight (sample 0): planning must gain."""
    (run,) = _script("oracle_mpc", "--starts", "4", "--samples", "64", "--iters", "2", "--switch", "10")
    assert run["oracle"]["survived"] == 4
    assert run["oracle"]["mean_distance_m"] < run["best_classical"]["mean_distance_m"] - 0.002


def test_the_oracle_plans_with_the_commands_already_in_flight():
    """With one step of delay the command sent last is still to come: a planner that forgets it
    flies these 4 starts at 0.661 m (3 survive) against the flight it starts from, 0.147 m."""
    (run,) = _script("oracle_mpc", "--starts", "4", "--samples", "128", "--iters", "4", "--switch", "40",
                     "--error", "delay 1 step")
    assert run["oracle"]["survived"] == 4
    assert run["oracle"]["mean_distance_m"] < run["best_classical"]["mean_distance_m"] - 0.005


def test_the_oracles_dagger_starts_from_the_shipped_network_and_saves_one_that_flies(tmp_path):
    from policy.actor import load_actor
    from training.sac import Actor

    actor = Actor((256, 256), obs_size=46)
    init_from(actor, "delay_clone")
    obs = np.random.default_rng(0).normal(0.0, 0.5, (8, 46)).astype(np.float32)
    np.testing.assert_allclose(Clone(actor).act(obs), load_actor("delay_clone").act_batch(obs), atol=1e-5)
    with pytest.raises(ValueError, match="do not fit"):
        init_from(Actor((64, 64), obs_size=46), "delay_clone")

    save = tmp_path / "run"
    rounds = _script("oracle_clone", "--rounds", "2", "--starts", "4", "--steps", "12", "--switch", "4",
                     "--samples", "16", "--iters", "1", "--updates", "20", "--batch", "64", "--test-starts", "4",
                     "--init", "delay_clone", "--save", str(save),
                     "--anchor-config", str(HISTORY / "clone_delay_dC.json"), "--anchor-envs", "8",
                     "--anchor-steps", "10", "--delays", "0", "1", "--yaw-steps", "4", "--path-flights", "3",
                     "--path-steps", "10")
    assert [r.get("round") for r in rounds] == [None, 0, 1]
    # the planner's, the yaw steps', the moving-target flights', the anchor's
    assert rounds[1]["labels"] == 4 * 12 + 4 * 12 + 3 * 10 + 8 * 10
    paths = {f"{p} {v}" for p in ("line", "square", "sine") for v in (0.2, 1.5)}
    assert set(rounds[0]["best_classical_paths"]) == set(rounds[1]["clone_paths"]) == paths
    assert rounds[1]["clone_delay_1"]["episodes"] == 4 and "clone_delay_0" not in rounds[1]
    assert rounds[0]["best_classical"]["episodes"] == 4
    assert rounds[2]["labels"] > rounds[1]["labels"] > 8 * 10  # the anchor's 80 a round beside the oracle's
    net = load_actor(f"{save}.round1.npz")
    assert net.observation == "history" and net.trained_by == (
        f"DAgger on the oracle's sampling planner (training.oracle_clone: 2 rounds from 'delay_clone' with 4 yaw "
        f"steps and 3 moving-target flights a round labelled by the best classical controller, "
        f"{rounds[2]['labels']} labels), no SAC step")
    assert np.all(np.abs(net.act_batch(obs)) <= 1.0)

    # went on from round 1: its file's own words name the rounds before
    more = _script("oracle_clone", "--rounds", "1", "--starts", "4", "--steps", "12", "--switch", "4",
                   "--samples", "16", "--iters", "1", "--updates", "20", "--batch", "64", "--test-starts", "4",
                   "--init", "delay_clone", "--resume", f"{save}.round1", "--save", str(tmp_path / "more"))
    assert more[1]["labels"] == rounds[2]["labels"] + 4 * 12
    assert load_actor(tmp_path / "more.round0.npz").trained_by == (
        f"DAgger on the oracle's sampling planner (training.oracle_clone: 2 rounds from 'delay_clone' with 4 yaw "
        f"steps and 3 moving-target flights a round labelled by the best classical controller, then 1, "
        f"{more[1]['labels']} labels), no SAC step")


def test_a_resumed_dagger_counts_the_rounds_it_went_on_from():
    import argparse

    from training.oracle_clone import trained_by

    resumed = argparse.Namespace(init="delay_clone", yaw_steps=512, path_flights=0, resume="runs/oclone/d3.round4")
    assert trained_by(resumed, 1, 629760) == (
        "DAgger on the oracle's sampling planner (training.oracle_clone: 5 rounds from 'delay_clone', then 1 "
        "with 512 yaw steps a round labelled by the best classical controller, 629760 labels), no SAC step")


def test_the_moving_target_flights_follow_the_path_labelled_by_the_best_classical_controller():
    """``--path-flights``: the best classical controller's own flights after a moving target stay
    on it, the target moves (its velocity in the observation), and each label is that
    controller's action for the state seen."""
    from firmware_bridge.pid_agents import best_classical_agent
    from policy.observation import OBSERVATION_LAYOUT as L
    from training.oracle_clone import fly_path_flights

    obs, labels = fly_path_flights(16, None, 60, np.random.default_rng(0))
    assert obs.shape == (16 * 60, 46) and labels.shape == (16 * 60, 4)  # nobody lost the target
    np.testing.assert_allclose(labels, best_classical_agent().act(obs, None), atol=1e-6)
    speeds = np.linalg.norm(obs[:, L["target_velocity_ned"]], axis=1)
    assert np.median(speeds) > 0.2 and 1.5 < speeds.max() <= 2.0 + 1e-6  # 0.2-2 m/s (0 where a path ended)
    assert np.median(np.linalg.norm(obs[:, L["relative_position_ned"]], axis=1)) < 0.2


def test_the_yaw_steps_labeller_turns_in_place():
    """``--yaw-steps`` flights are labelled by the best classical controller: on JSBSim it turns
    the 90° and the 162° step within 5° in 1.0 / 1.6 s, less than 1 mm from the target."""
    import math

    from firmware_bridge.pid_agents import best_classical_agent
    from training.evaluate import yaw_step

    for deg, seconds in ((90, 1.0), (162, 1.6)):
        r = yaw_step(best_classical_agent(), math.radians(deg))
        assert r["survived"] and r["reached_s"] <= seconds + 1e-9 and r["max_distance_m"] < 1e-3, r


def test_the_oracles_dagger_refuses_a_delay_without_the_network_that_flies_it():
    out = subprocess.run([sys.executable, "-m", "training.oracle_clone", "--delays", "0", "2"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "--delays needs --init" in out.stderr


@pytest.mark.parametrize(("name", "nominal_m", "two_step_m", "two_step_survived"), [
    ("oracle_clone", 0.1400, 0.2453, 215),  # the DAgger on the oracle, with the delays ('oracle''s start)
    ("oracle", 0.1363, 0.2402, 215),  # residual SAC on it, seed 1's kept actor
    ("oracle_yaw_clone", 0.13935, 0.24465, 215),  # one more round with yaw steps
    ("oracle_yaw", 0.13510, 0.23991, 215),  # residual SAC on it, seed 1's kept actor
    ("oracle_path_clone", 0.13886, 0.23535, 216),  # two more rounds with moving targets (the default's start)
    ("oracle_path", 0.13450, 0.23972, 215),  # residual SAC on it, seed 1's kept actor: the default
])
def test_the_shipped_networks_fly_their_documented_rows_on_the_twin(name, nominal_m, two_step_m, two_step_survived):
    """docs/history/ablation_oracle_clone.md and the TRAINING.md files quote these networks' 216
    nominal and two-step rows (JSBSim's, within 3e-6 m of the twin's: tests/test_headline.py)."""
    from training import evaluate as E

    agent = E.agent_for(name)
    nominal, _ = E.robustness(agent, simulator="twin")
    assert nominal["survived"] == 216
    assert abs(nominal["mean_distance_m"] - nominal_m) < 5e-5
    delayed = E.model_error(agent, names=["delay 2 steps"], simulator="twin")["delay 2 steps"]
    assert delayed["survived"] == two_step_survived
    assert abs(delayed["mean_distance_m"] - two_step_m) < 5e-5


def test_the_oracle_policys_documented_config_is_the_one_its_run_saved():
    """policy/weights/oracle/TRAINING.md's command trains from docs/history/residual_sac_rOD.json: it
    is the run's saved config but for the start's name (the file the run read ships as
    'oracle_clone')."""
    from policy.actor import ORACLE_WEIGHTS
    from training.sac_config import SACConfig

    documented = SACConfig.from_dict(json.loads((HISTORY / "residual_sac_rOD.json").read_text())).to_json()
    saved = json.loads((ORACLE_WEIGHTS.parent / "train_config.json").read_text())
    assert documented["residual_base"] == "oracle_clone"
    assert saved["residual_base"] == "docs/history/oracle_clone_d3.round4.npz"
    assert {**saved, "residual_base": "oracle_clone"} == documented


@pytest.mark.parametrize(("name", "config", "saved_start", "sibling"), [
    ("oracle_yaw", "residual_sac_rOY.json", "/work/runs/oclone/y1.round0.npz", "residual_sac_rOD.json"),
    ("oracle_path", "residual_sac_rOP.json", "/work/runs/oclone/p1.round1.npz", "residual_sac_rOY.json"),
])
def test_a_residual_policys_documented_config_is_the_one_its_run_saved(name, config, saved_start, sibling):
    """policy/weights/NAME/TRAINING.md's command trains from docs/history/CONFIG: the run's saved
    config but for the start's name (the file the run read ships as NAME_clone), and its sibling's
    config (the same SAC) but for its start."""
    from policy.actor import SHIPPED
    from training.sac_config import SACConfig

    documented = SACConfig.from_dict(json.loads((HISTORY / config).read_text())).to_json()
    saved = json.loads((SHIPPED[name].parent / "train_config.json").read_text())
    same_sac = SACConfig.from_dict(json.loads((HISTORY / sibling).read_text())).to_json()
    start = {"residual_base": f"{name}_clone"}
    assert documented["residual_base"] == start["residual_base"] and saved["residual_base"] == saved_start
    assert {**saved, **start} == documented == {**same_sac, **start}


def test_the_default_is_oracle_path():
    from policy.actor import DEFAULT_WEIGHTS, ORACLE_PATH_WEIGHTS

    assert DEFAULT_WEIGHTS == ORACLE_PATH_WEIGHTS


def test_the_default_policys_start_is_the_file_its_run_read():
    """The start ships as 'oracle_path_clone': the default (one network, training.sac.residual_actor)
    holds its weights, frozen, in the base's blocks of every layer, and its units read nothing of
    the branch's."""
    from policy.actor import load_actor

    start, default = load_actor("oracle_path_clone"), load_actor("default")
    assert default.trained_by.startswith(f"residual SAC on the frozen 'oracle_path_clone' ({start.trained_by})")
    rows = start.layers[0][0].shape[0]
    for (w, b), (ws, bs) in zip(default.layers[:-1], start.layers[:-1], strict=True):
        units = ws.shape[1]
        np.testing.assert_array_equal(w[:rows, :units], ws)
        np.testing.assert_array_equal(b[:units], bs)
        assert not w[rows:, :units].any()  # the base's units read only the base's inputs
        rows = units
    np.testing.assert_array_equal(default.layers[-1][0][:rows], start.layers[-1][0])  # the mean's base part
