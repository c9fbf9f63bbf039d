"""The headline result, measured: the shipped policy flown through the paper's robustness protocol
(216 episodes x 250 steps, ~54k env steps) here, in CI, not read from what training wrote."""

from __future__ import annotations

import json
import re

import pytest

from policy.actor import DEFAULT_WEIGHTS, PAPER_WEIGHTS, load_actor
from tests.sitl import ROOT
from training.evaluate import PolicyAgent, robustness


def test_the_paper_policy_meets_its_documented_robustness_figures():
    documented = json.loads(PAPER_WEIGHTS.with_suffix(".json").read_text())["eval"]
    results_md = (ROOT / "docs" / "results.md").read_text()
    row = re.search(r"\| mean distance \[m\] \| \*\*([0-9.]+)\*\*", results_md)
    assert row is not None, "docs/results.md has no headline mean-distance row"
    assert float(row.group(1)) == pytest.approx(documented["mean_distance_m"], abs=5e-4)  # the docs say the same

    summary, _ = robustness(PolicyAgent(load_actor("paper")))
    assert summary["episodes"] == 216
    assert summary["survived"] == 216
    assert summary["mean_distance_m"] == pytest.approx(float(row.group(1)), rel=0.01)
    assert summary["median_final_distance_m"] == pytest.approx(documented["median_final_distance_m"], rel=0.01)


def test_the_default_policy_meets_the_robustness_figures_its_training_recorded():
    """The default (general) policy's file records its validation figures at the checkpoint it
    is; flown here through the same 216 starts they come out the same."""
    documented = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())["eval"]
    summary, _ = robustness(PolicyAgent(load_actor("default")))
    assert summary["survived"] == documented["survived"] == 216
    assert summary["mean_distance_m"] == pytest.approx(documented["mean_distance_m"], rel=0.01)
    assert summary["median_final_distance_m"] == pytest.approx(documented["median_final_distance_m"], rel=0.01)
