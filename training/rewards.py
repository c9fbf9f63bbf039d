"""The training rewards, by name, and their weights: pure arithmetic, one home for the env
(training/env.py, which adds the heading term of "general") and the config
(training/sac_config.py: SACConfig.reward_* default to RewardWeights')."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class RewardWeights:
    """The training rewards' weights (the defaults are the shipped rewards').  One per term, so a
    sweep can search them (SACConfig.reward_*); evaluation always uses the paper's metrics."""

    distance: float = 1.0
    """Per metre from the target."""
    rates: float = 1.0
    """Scales the paper's body-rate weights (0.05 |p| + 0.05 |q| + 0.1 |r|, rad/s)."""
    precision_bonus: float = 0.5
    """'precision' and 'general': the height of the bonus that peaks at the target."""
    precision_scale_m: float = 0.1
    """Its width: exp(-(d / scale)^2)."""
    precision_cusp: float = 0.0
    """'precision' and 'general': the height of a second bonus, exp(-d / precision_scale_m), whose
    slope does not vanish at the target as the Gaussian's does: the last millimetres pay
    (precision_cusp / precision_scale_m per metre there).  0 in every reward trained before."""
    distance_cap_m: float = 1.5
    """'general': the distance beyond which a metre further costs nothing more.  Above 1.5 m
    the step's alive constant grows with it (2.5 + distance * (cap - 1.5)), so a step alive
    still pays; issue #23: with 1.5 the first metre of the 216 starts' approach (2.2 m away)
    earned nothing, while the tables' mean distance counts all of it."""
    heading: float = 0.2
    """'general': per (1 - cos(heading error to the target yaw))."""
    action_change: float = 0.0
    """Any reward: per squared change of the action sent from the previous step's (summed over
    the motors; the smoothness term of L2F and RAPTOR, which a delayed link punishes).  0 in
    every reward trained before issue #23; the envs subtract it."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"reward weight {f.name} must be a finite number >= 0, got {v!r}")
        if self.precision_scale_m <= 0:
            raise ValueError(f"reward weight precision_scale_m must be > 0, got {self.precision_scale_m}")
        if self.distance_cap_m < 1.5:
            raise ValueError(f"reward weight distance_cap_m must be >= 1.5 (the general reward's alive "
                             f"constant is built on it), got {self.distance_cap_m}")


DEFAULT_REWARD_WEIGHTS = RewardWeights()


def _exp(x):
    """math.exp for a number (the JSBSim env's floats, as its policies were trained), numpy's for
    arrays (the twin's batch): the rewards below take either."""
    return np.exp(x) if isinstance(x, np.ndarray) else math.exp(x)


def paper_reward(distance: float, p: float, q: float, r: float, w: RewardWeights = DEFAULT_REWARD_WEIGHTS) -> float:
    # term by term, as the shipped policies were trained (the same floats with the default weights)
    return 1.5 - w.distance * distance - w.rates * 0.05 * abs(p) - w.rates * 0.05 * abs(q) - w.rates * 0.1 * abs(r)


def precision_reward(distance: float, p: float, q: float, r: float,
                     w: RewardWeights = DEFAULT_REWARD_WEIGHTS) -> float:
    """The paper's reward plus a bonus that peaks at the target (sharpens the last 10 cm)."""
    return _with_cusp(paper_reward(distance, p, q, r, w)
                      + w.precision_bonus * _exp(-((distance / w.precision_scale_m) ** 2)), distance, w)


def general_reward(distance: float, p: float, q: float, r: float, w: RewardWeights = DEFAULT_REWARD_WEIGHTS) -> float:
    """For starts and targets far apart: every step alive is worth more than it costs.

    The paper's reward goes negative beyond ~1.5 m, so far from the target an agent learns that
    crashing early pays (measured: no survivor after 200k steps on the general task).  Here the
    distance (at ``w.distance_cap_m``) and rate terms are capped, so a step alive is always
    positive; the precision bonus still peaks at the target.  The env subtracts
    ``w.heading * (1 - cos(heading error))``.
    """
    rates = np.minimum(w.rates * (0.05 * abs(p) + 0.05 * abs(q) + 0.1 * abs(r)), 0.4)
    alive = 2.5 + w.distance * (w.distance_cap_m - 1.5)
    return _with_cusp(alive - w.distance * np.minimum(distance, w.distance_cap_m) - rates
                      + w.precision_bonus * _exp(-((distance / w.precision_scale_m) ** 2)), distance, w)


def _with_cusp(reward, distance, w: RewardWeights):
    """The reward plus ``w.precision_cusp``'s bonus (none added at 0: the earlier rewards' floats)."""
    return reward + w.precision_cusp * _exp(-distance / w.precision_scale_m) if w.precision_cusp else reward


REWARDS = {"paper": paper_reward, "precision": precision_reward, "general": general_reward}
"""Training rewards by name; with "general" the env also subtracts the heading term."""
