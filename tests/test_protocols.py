"""The paper's evaluation sets are generated exactly."""

import itertools

import numpy as np
import pytest

from flightsim import paper
from flightsim.model import quaternion_to_euler
from training import protocols as P


def test_robustness_set_is_every_combination_once():
    states = P.robustness_start_states()
    assert len(states) == 216
    keys = set()
    for s in states:
        x, y, z = s.position_ned_m
        r, p, yw = quaternion_to_euler(s.quaternion_wxyz)
        keys.add((round(x, 6), round(-y, 6), round(-z, 6), round(r, 6), round(-p, 6), round(-yw, 6)))
        assert np.allclose(s.velocity_ned_mps, 0) and np.allclose(s.body_rates_radps, 0)
    expected = set(itertools.product((-1.5, 1.5), (-1.5, 1.5), (1.2, 2.2), (-0.78, 0.0, 0.78),
                                     (-0.78, 0.0, 0.78), (-0.78, 0.0, 0.78)))
    assert keys == expected


@pytest.mark.parametrize(("path", "speed", "steps"), [("line", 0.2, 525), ("line", 1.5, 70), ("square", 0.2, 565),
                                                      ("square", 1.5, 225), ("sine", 0.2, 900), ("sine", 1.5, 120)])
def test_trajectories_geometry_and_horizons(path, speed, steps):
    t = paper.trajectory(path, speed)
    assert t.steps == steps and t.positions_ned.shape == (steps + 1, 3)
    step_len = np.linalg.norm(np.diff(t.positions_ned, axis=0), axis=1)
    if path != "sine":
        assert np.allclose(step_len[step_len > 1e-9].max(), speed * 0.05, rtol=1e-6)
    else:
        assert step_len.max() <= speed * 0.05 + 1e-9
    up = t.positions_ned * [1, -1, -1]
    if path == "line":
        assert np.allclose(up[0], [0, 0, 1.7]) and np.allclose(up[-1], [5.25, 0, 1.7])
    if path == "square":
        assert np.allclose(np.abs(up[:, :2]).max(), 0.721) and np.allclose(up[:, 2], 1.7)
        # counter-clockwise seen from above: from (+,-) the target moves to +y first
        assert up[5, 1] > up[0, 1]
    if path == "sine":
        assert up[:, 2].min() == pytest.approx(0.81, abs=0.01) and up[:, 2].max() == pytest.approx(2.99, abs=0.01)
        assert paper.path_length_m("sine") == pytest.approx(9.07, abs=0.01)
        assert up[-1, 0] <= 2.0


def test_recovery_start():
    s = P.recovery_start_state()
    assert np.allclose(s.position_ned_m, [0, 0, -6])
    r, p, y = quaternion_to_euler(s.quaternion_wxyz)
    assert abs(abs(p) - np.pi / 2) < 1e-6


def test_the_mean_distance_by_time_splits_each_episodes_mean_into_windows_that_add_up():
    from training.evaluate import EpisodeResult, mean_distance_by_time

    long = EpisodeResult(True, 100, np.arange(100, dtype=float), 0.0)  # 50 ms steps: 5 s
    crashed = EpisodeResult(False, 4, np.array([2.0, 2.0, 2.0, 2.0]), 0.0)  # ends in the first window
    shares = mean_distance_by_time([long, crashed], edges_s=(0.0, 0.5, 2.0))
    assert list(shares) == ["0-0.5 s", "0.5-2 s", "2 s-end"]
    assert shares["0-0.5 s"] == pytest.approx((sum(range(10)) / 100 + 2.0) / 2)  # steps 0-9; all four of the crash
    assert shares["0.5-2 s"] == pytest.approx(sum(range(10, 40)) / 100 / 2)
    assert shares["2 s-end"] == pytest.approx(sum(range(40, 100)) / 100 / 2)
    assert sum(shares.values()) == pytest.approx(np.mean([long.mean_distance_m, crashed.mean_distance_m]))
    with pytest.raises(ValueError, match="no episodes"):
        mean_distance_by_time([])
