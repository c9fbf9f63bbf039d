"""The headline results, measured: the shipped policies flown through the paper's robustness
protocol (216 episodes x 250 steps, ~54k env steps) here, in CI, not read from what training
wrote. The figures come from the data beside the weights; the pages that quote them are checked
to say the same."""

from __future__ import annotations

import json

import pytest

from policy.actor import DEFAULT_WEIGHTS, GENERAL_WEIGHTS, PAPER_WEIGHTS, load_actor
from tests.sitl import ROOT
from training.evaluate import PolicyAgent, robustness

QUOTING = (ROOT / "README.md", ROOT / "docs" / "results.md")
"""The pages that quote the headline figures."""


def _quoted_everywhere(figure: float) -> None:
    for page in QUOTING:
        assert f"{figure:.3f}" in page.read_text(), f"{page.relative_to(ROOT)} does not quote {figure:.3f}"


def test_the_paper_policy_meets_its_documented_robustness_figures():
    documented = json.loads(PAPER_WEIGHTS.with_suffix(".json").read_text())["eval"]
    _quoted_everywhere(documented["mean_distance_m"])  # the docs say the same

    summary, _ = robustness(PolicyAgent(load_actor("paper")))
    assert summary["episodes"] == 216
    assert summary["survived"] == 216
    assert summary["mean_distance_m"] == pytest.approx(documented["mean_distance_m"], rel=0.01)
    assert summary["median_final_distance_m"] == pytest.approx(documented["median_final_distance_m"], rel=0.01)


def test_the_default_policy_meets_the_robustness_figures_its_training_recorded():
    """The default ('oracle_path') policy's file records its figures on JSBSim at the checkpoint it is,
    and its evaluation (``eval.json`` beside it, every protocol) the same 216 starts; flown here
    through them they come out the same."""
    documented = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())["eval_jsbsim"]
    evaluated = json.loads((DEFAULT_WEIGHTS.parent / "eval.json").read_text())["default"]["robustness"]
    assert evaluated["mean_distance_m"] == pytest.approx(documented["mean_distance_m"], abs=1e-6)
    _quoted_everywhere(evaluated["mean_distance_m"])

    summary, _ = robustness(PolicyAgent(load_actor("default")))
    assert summary["survived"] == documented["survived"] == evaluated["survived"] == 216
    assert summary["mean_distance_m"] == pytest.approx(documented["mean_distance_m"], rel=0.01)
    assert summary["median_final_distance_m"] == pytest.approx(documented["median_final_distance_m"], rel=0.01)
    assert summary["median_final_distance_m"] <= 0.005  # issue #23's bar


def test_the_default_flies_through_a_100_ms_delay_that_the_best_classical_controller_does_not():
    """Issue #23's headline: with every command applied two control steps (100 ms) late the
    default survives the 216 starts close to the target, and the best classical controller (the
    labeller of its clone's late states and yaw steps) falls from every one; its figures are those its
    evaluation recorded."""
    from firmware_bridge.pid_agents import best_classical_agent
    from training.evaluate import model_error

    default = model_error(PolicyAgent(load_actor("default")), names=["delay 2 steps"])["delay 2 steps"]
    classical = model_error(best_classical_agent(), names=["delay 2 steps"])["delay 2 steps"]
    assert default["survived"] >= 205 and default["mean_distance_m"] <= 0.35
    assert classical["survived"] == 0
    recorded = json.loads((DEFAULT_WEIGHTS.parent / "eval.json").read_text())["default"]["model_error"]
    assert default["mean_distance_m"] == pytest.approx(recorded["delay 2 steps"]["mean_distance_m"], abs=1e-6)
    _quoted_everywhere(default["mean_distance_m"])


def test_the_sac_policy_meets_its_recorded_figures_and_beats_its_start():
    """'sac' is residual SAC on the general policy ('clone', its frozen start): flown here through the 216
    starts it comes out as its training recorded, and closer to the target than its start."""
    from policy.actor import SAC_WEIGHTS

    documented = json.loads(SAC_WEIGHTS.with_suffix(".json").read_text())["eval_jsbsim"]
    start = json.loads(GENERAL_WEIGHTS.with_suffix(".json").read_text())["eval"]
    _quoted_everywhere(documented["mean_distance_m"])
    actor = load_actor("sac")
    assert actor.observation == "history" and actor.trained_by.startswith("residual SAC on the frozen")

    summary, _ = robustness(PolicyAgent(actor))
    assert summary["survived"] == documented["survived"] == 216
    assert summary["mean_distance_m"] == pytest.approx(documented["mean_distance_m"], rel=0.01)
    assert summary["median_final_distance_m"] <= 0.005
    assert summary["mean_distance_m"] < 0.95 * start["mean_distance_m"]


def test_the_oracle_policy_is_closer_than_the_best_classical_controller_on_the_216():
    """'oracle' (residual SAC on the oracle's DAgger, its frozen start 'oracle_clone'): flown here
    through the 216 starts on JSBSim it comes out as its evaluation recorded, closer to the target
    than its start and than the best classical controller flown beside it (issue #23's nominal bar,
    which the default misses), with the median final under 5 mm."""
    from firmware_bridge.pid_agents import best_classical_agent
    from policy.actor import ORACLE_CLONE_WEIGHTS, ORACLE_WEIGHTS

    recorded = json.loads((ORACLE_WEIGHTS.parent / "eval.json").read_text())
    start = json.loads((ORACLE_CLONE_WEIGHTS.parent / "ablation_jsbsim.json").read_text())["oracle_clone"]["nominal"]
    _quoted_everywhere(recorded["oracle"]["robustness"]["mean_distance_m"])

    oracle, _ = robustness(PolicyAgent(load_actor("oracle")))
    classical, _ = robustness(best_classical_agent())
    for summary, name in ((oracle, "oracle"), (classical, "best-classical")):
        assert summary["survived"] == 216
        assert summary["mean_distance_m"] == pytest.approx(recorded[name]["robustness"]["mean_distance_m"], abs=1e-6)
    assert oracle["mean_distance_m"] < classical["mean_distance_m"]
    assert oracle["mean_distance_m"] < start["mean_distance_m"] - 0.003  # what SAC added: 0.1400 -> 0.1363 m
    assert oracle["median_final_distance_m"] <= 0.005
