"""The vectorised twin (flightsim/twin.py) against the JSBSim model it batches
(flightsim.model.ArDroneModel): one control step over a seeded set of states across the
envelope, a few steps with every model option and a wind that changes between steps, and
landings and impacts on the floor (more of the floor: tests/test_twin_floor.py).

``python -m tests.test_twin [N]`` prints the one-step figures over N states (default 10,000).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from flightsim import constants as C
from flightsim import frames
from flightsim.model import ArDroneModel, ModelOptions, state_at
from flightsim.twin import Twin


def _random_quaternions(rng, n):
    q = rng.normal(size=(n, 4))  # uniform over all attitudes, upside down included
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _attitude_error(twin_quat, euler_ref):
    """Angle (rad) of the rotation between the twin's attitude and JSBSim's (from its Euler angles)."""
    ref = np.array([frames.euler_to_quaternion(*e) for e in euler_ref])
    got = np.asarray(twin_quat).T
    vec = ref[:, :1] * got[:, 1:] - got[:, :1] * ref[:, 1:] - np.cross(ref[:, 1:], got[:, 1:])  # of conj(ref) * got
    return 2.0 * np.arcsin(np.clip(np.linalg.norm(vec, axis=1), 0.0, 1.0))


def one_step_errors(n: int, seed: int = 0, model: ArDroneModel | None = None) -> dict[str, np.ndarray]:
    """Per-state error (position m, velocity m/s, attitude rad, rates rad/s; max over axes) of one
    50 ms control step from n seeded airborne states: position +-3 m, 0.5-6 m up, any attitude,
    velocity +-3 m/s and rates +-4 rad/s per axis, the motors' PWM and the command anywhere in
    [0, 100]."""
    rng = np.random.default_rng(seed)
    pos = np.c_[rng.uniform(-3, 3, (n, 2)), -rng.uniform(0.5, 6.0, n)]
    vel, rates = rng.uniform(-3, 3, (n, 3)), rng.uniform(-4, 4, (n, 3))
    quat = _random_quaternions(rng, n)
    pwm, cmd = rng.uniform(0, 100, (n, 4)), rng.uniform(0, 100, (n, 4))
    model = model or ArDroneModel()
    ref = np.zeros((n, 12))
    for i in range(n):
        model.reset(state_at(pos[i], frames.quaternion_to_euler(quat[i]), vel[i], rates[i], pwm[i]))
        model.step_unchecked(list(cmd[i]))
        ref[i] = model.raw_state()
    twin = Twin(n)
    twin.reset(np.arange(n), pos, vel, quat, rates, pwm)
    twin.step(cmd)
    return {"position_m": np.abs(twin.pos.T - ref[:, 0:3]).max(axis=1),
            "velocity_mps": np.abs(twin.vel.T - ref[:, 3:6]).max(axis=1),
            "attitude_rad": _attitude_error(twin.quat, ref[:, 6:9]),
            "rates_radps": np.abs(twin.rates.T - ref[:, 9:12]).max(axis=1)}


def summary(errors: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    return {k: {"max": float(v.max()), "p99": float(np.quantile(v, 0.99))} for k, v in errors.items()}


# Measured over 10,000 states (python -m tests.test_twin): max / p99 position 1.5e-7 / 1.3e-7 m,
# velocity 1.7e-7 / 1.3e-7 m/s, attitude 3.5e-8 / 3.2e-8 rad, rates 7.5e-8 / 5.8e-8 rad/s -- the
# rounding of JSBSim's units (ft, slug, lbf) and its spherical planet.  The bounds are 2.5-4x that:
# a changed integrator, a force one substep early or late, or a constant off by 1e-6 fails them.
ONE_STEP_BOUNDS = {"position_m": (4e-7, 3e-7), "velocity_mps": (5e-7, 3e-7), "attitude_rad": (1.5e-7, 1e-7),
                   "rates_radps": (3e-7, 2e-7)}


def test_one_control_step_matches_jsbsim_across_the_envelope():
    figures = summary(one_step_errors(400, seed=0))
    for name, (worst, p99) in ONE_STEP_BOUNDS.items():
        assert figures[name]["max"] < worst and figures[name]["p99"] < p99, (name, figures)


def test_every_model_option_and_a_changing_wind_over_ten_steps():
    """Motor lag, drag, the literature fits, per-motor thrust scales, mass and inertia, and an
    external force set between steps (as the env's gusts are): ten steps in a row."""
    rng = np.random.default_rng(1)
    n, steps = 60, 10
    model = ArDroneModel()
    opts = [ModelOptions(
        motor_time_constant_s=float(rng.uniform(0.0, 0.06)), linear_drag_n_per_mps=float(rng.uniform(0.0, 0.2)),
        thrust_fits=tuple(C.PER_MOTOR_THRUST_FITS[j] for j in rng.permutation(4)) if i % 2 else None,
        mass_scale=float(rng.uniform(0.8, 1.2)), inertia_scale=tuple(rng.uniform(0.95, 1.1, 3) * (1.0, 1.0, 0.85)),
        thrust_scale=tuple(rng.uniform(0.85, 1.0, 4)), external_force_ned_n=tuple(rng.normal(0.0, 0.3, 3)))
        for i in range(n)]
    pos = np.c_[rng.uniform(-3, 3, (n, 2)), -rng.uniform(6.0, 9.0, n)]  # no floor within reach
    vel, rates, quat = rng.uniform(-2, 2, (n, 3)), rng.uniform(-2, 2, (n, 3)), _random_quaternions(rng, n)
    pwm0, cmd, wind = rng.uniform(20, 80, (n, 4)), rng.uniform(20, 80, (steps, n, 4)), rng.normal(0, 0.3, (steps, n, 3))
    ref = np.zeros((steps, n, 12))
    for i in range(n):
        model.reset(state_at(pos[i], frames.quaternion_to_euler(quat[i]), vel[i], rates[i], pwm0[i]), opts[i])
        for k in range(steps):
            model.step_unchecked(list(cmd[k, i]))
            model.set_external_force(wind[k, i])
            ref[k, i] = model.raw_state()
    twin = Twin(n)
    twin.reset(np.arange(n), pos, vel, quat, rates, pwm0, opts)
    for k in range(steps):
        twin.step(cmd[k])
        twin.set_external_force(wind[k])
    # measured after ten steps: position 2.2e-6 m, velocity 2.1e-6 m/s, attitude 3.3e-7 rad, rates 1.7e-7 rad/s
    assert np.abs(twin.pos.T - ref[-1, :, 0:3]).max() < 5e-6
    assert np.abs(twin.vel.T - ref[-1, :, 3:6]).max() < 5e-6
    assert _attitude_error(twin.quat, ref[-1, :, 6:9]).max() < 1e-6
    assert np.abs(twin.rates.T - ref[-1, :, 9:12]).max() < 5e-7
    assert np.allclose(twin.pwm[:, -1], model.motor_pwm, rtol=0, atol=1e-12)  # the lagged motors alike


def fly_both(pos, euler, vel, rates, pwm0, cmd) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """JSBSim and the twin from the same n starts ((n, 3) each, Euler angles, (n, 4) PWM) under the
    same (steps, n, 4) commands: per control step and vehicle the state errors (as
    :func:`one_step_errors`, (steps, n) each) and both models' ground contact ((steps, n) bools)."""
    steps, n = cmd.shape[:2]
    model = ArDroneModel()
    ref = np.zeros((steps, n, 12))
    ground_ref = np.zeros((steps, n), dtype=bool)
    for i in range(n):
        model.reset(state_at(pos[i], euler[i], vel[i], rates[i], pwm0[i]))
        for k in range(steps):
            model.step_unchecked(list(cmd[k, i]))
            ref[k, i] = model.raw_state()
            ground_ref[k, i] = model.on_ground()
    twin = Twin(n)
    twin.reset(np.arange(n), pos, vel, [frames.euler_to_quaternion(*e) for e in euler], rates, pwm0)
    errors = {name: np.zeros((steps, n)) for name in ONE_STEP_BOUNDS}
    ground = np.zeros((steps, n), dtype=bool)
    for k in range(steps):
        twin.step(cmd[k])
        ground[k] = twin.on_ground()
        errors["position_m"][k] = np.abs(twin.pos.T - ref[k, :, 0:3]).max(axis=1)
        errors["velocity_mps"][k] = np.abs(twin.vel.T - ref[k, :, 3:6]).max(axis=1)
        errors["attitude_rad"][k] = _attitude_error(twin.quat, ref[k, :, 6:9])
        errors["rates_radps"][k] = np.abs(twin.rates.T - ref[k, :, 9:12]).max(axis=1)
    return errors, ground_ref, ground


def first_contact(ground: np.ndarray) -> np.ndarray:
    """(steps, n) True on each vehicle's first control step that ends in contact."""
    return ground & (np.cumsum(ground, axis=0) == 1)


def check(errors: dict[str, np.ndarray], mask: np.ndarray, bounds: dict[str, tuple[float, float]]) -> None:
    """Max and p99 of each error over the (step, vehicle) pairs of ``mask`` below ``bounds``."""
    figures = summary({k: v[mask] for k, v in errors.items()})
    for name, (worst, p99) in bounds.items():
        assert figures[name]["max"] < worst and figures[name]["p99"] < p99, (name, figures)


# Figures (max / p99) over the control steps that end in contact, either model's, of the seeded
# landings below, each vehicle flown 20 steps (1 s) on both from the same start:
#   without friction (the twin before it had JSBSim's):  position 2.2 / 1.6 m, velocity 6.2 / 4.3
#     m/s, attitude 3.1 / 3.1 rad, rates 21 / 16 rad/s; the impact step alone: 0.04 / 0.03 m,
#     1.6 / 1.4 m/s, 0.21 / 0.18 rad, 8.2 / 7.6 rad/s; contact agreed on 87 % of the steps.
#   with it: position 4.5e-6 / 5.7e-7 m, velocity 9.8e-5 / 6.3e-6 m/s, attitude 9.0e-5 / 4.1e-6
#     rad, rates 5.7e-4 / 4.3e-5 rad/s; the impact step alone 2.3e-7 / 1.4e-7 m, 4.8e-6 / 3.7e-6
#     m/s, 1.0e-6 / 6.6e-7 rad, 1.8e-5 / 1.3e-5 rad/s; contact agreed on every step.
# A step's own error is ~1e-6 (tests/test_twin_floor.py); a vehicle that bounces and tumbles for a
# second amplifies it (the worst grows ~1.5x a step).  The bounds are ~2x the figures.
LANDING_BOUNDS = {"position_m": (1e-5, 1.5e-6), "velocity_mps": (2e-4, 1.5e-5), "attitude_rad": (2e-4, 1e-5),
                  "rates_radps": (1.2e-3, 1e-4)}
LANDING_IMPACT_BOUNDS = {"position_m": (5e-7, 3e-7), "velocity_mps": (1e-5, 8e-6), "attitude_rad": (2e-6, 1.5e-6),
                         "rates_radps": (4e-5, 3e-5)}


def test_the_floor_ends_the_same_landings_and_impacts():
    """The crash rule's input, the first control step a contact point touches the floor, and the
    states through contact (friction included), over seeded descents (0.25-1 m up, sinking at up
    to 3 m/s, tilted, spinning)."""
    rng = np.random.default_rng(2)
    n, steps = 200, 20
    pos = np.c_[rng.uniform(-1, 1, (n, 2)), -rng.uniform(0.25, 1.0, n)]
    vel = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(-0.5, 3.0, n)]
    euler = np.c_[rng.uniform(-0.8, 0.8, (n, 2)), rng.uniform(-3, 3, n)]
    rates, pwm0, cmd = rng.uniform(-1, 1, (n, 3)), rng.uniform(20, 60, (n, 4)), rng.uniform(20, 60, (steps, n, 4))
    errors, ref, got = fly_both(pos, euler, vel, rates, pwm0, cmd)
    first = lambda g: np.where(g.any(axis=0), g.argmax(axis=0), -1)  # noqa: E731
    assert (first(ref) >= 0).mean() > 0.9  # the set is of landings and impacts
    assert (first(ref) == first(got)).mean() >= 0.99  # measured: 1.0
    assert (ref == got).mean() >= 0.999  # measured: 1.0 (0.87 without friction)
    check(errors, ref | got, LANDING_BOUNDS)
    check(errors, first_contact(ref), LANDING_IMPACT_BOUNDS)


def test_reset_of_some_vehicles_leaves_the_others():
    twin = Twin(3)
    s = state_at((0.0, 0.0, -2.0))
    twin.reset_states([0, 1, 2], [s] * 3)
    twin.step(np.full((3, 4), C.HOVER_PWM + 5))
    before = twin.pos[:, 0].copy()
    twin.reset_states([1], [state_at((1.0, 2.0, -3.0))], ModelOptions(mass_scale=1.1))
    assert np.array_equal(twin.pos[:, 0], before) and np.array_equal(twin.pos[:, 1], [1.0, 2.0, -3.0])
    assert twin._mass[1] == pytest.approx(1.1 * C.MASS_KG) and twin._mass[0] == C.MASS_KG
    twin.step(np.full((3, 4), C.HOVER_PWM))
    assert abs(twin.pos[2, 1] + 3.0) < 0.02  # 10 % heavier, hover PWM: sinks, slowly


def test_copies_of_vehicles_step_on_as_their_originals():
    """Twin.copy_from (a planner's rollouts): each copy flies the original's next steps bit for
    bit, on the floor as well (the friction memory comes along), with its model options."""
    rng = np.random.default_rng(11)
    n, repeats = 5, 3
    pos = np.c_[rng.uniform(-1, 1, (n, 2)), [-0.2, -0.4, -3.0, -4.0, -5.0]]
    vel = np.c_[rng.uniform(-1, 1, (n, 2)), [2.0, 2.0, 0.0, 0.0, 0.0]]  # the low two strike the floor
    starts = [state_at(p, rng.uniform(-0.2, 0.2, 3), v, rng.uniform(-1, 1, 3)) for p, v in zip(pos, vel, strict=True)]
    original = Twin(n)
    original.reset_states(np.arange(n), starts, [ModelOptions(mass_scale=float(m), motor_time_constant_s=0.05)
                                                 for m in rng.uniform(0.8, 1.2, n)])
    cmd = C.HOVER_PWM + rng.uniform(-4, 4, (40, n, 4))
    for c in cmd[:20]:  # a history, and some on the floor
        original.step(c)
    copies = Twin(n * repeats)
    copies.copy_from(original, repeats)
    ground = np.zeros(n, dtype=bool)
    for c in cmd[20:]:
        original.step(c)
        copies.step(np.repeat(c, repeats, axis=0))
        ground |= original.on_ground()
    assert ground.any() and not ground.all()
    assert np.array_equal(copies._block, np.repeat(original._block, repeats, axis=0))
    with pytest.raises(ValueError, match="cannot hold"):
        Twin(7).copy_from(original, 2)


def test_the_batch_steps_the_same_on_every_core_as_on_one():
    """The twin's slices over the cores change no figure, in flight and on the floor (each slice
    has its own friction scratch; a shared one would mix two vehicles' contacts)."""
    import numba

    assert numba.config.NUMBA_NUM_THREADS > 1, "one core: nothing to compare"
    rng = np.random.default_rng(5)
    n, steps = 301, 30  # slices of uneven length
    pos = np.c_[rng.uniform(-1, 1, (n, 2)), -rng.uniform(0.1, 8.0, n)]  # some land within the steps
    euler, vel, rates = rng.uniform(-0.8, 0.8, (n, 3)), rng.uniform(-2, 2, (n, 3)), rng.uniform(-2, 2, (n, 3))
    starts = [state_at(*s) for s in zip(pos, euler, vel, rates, strict=True)]
    cmd = rng.uniform(10, 70, (steps, n, 4))
    options = [ModelOptions(mass_scale=float(m)) for m in rng.uniform(0.8, 1.2, n)]
    blocks, touched = [], []
    for threads in (1, numba.config.NUMBA_NUM_THREADS):
        twin = Twin(n, threads=threads)
        twin.reset_states(np.arange(n), starts, options)
        ground = np.zeros(n, dtype=bool)
        for c in cmd:
            twin.step(c)
            ground |= twin.on_ground()
        blocks.append(twin._block.copy())
        touched.append(ground)
    assert 0.2 < touched[0].mean() < 0.9 and np.array_equal(touched[0], touched[1])
    assert np.array_equal(blocks[0], blocks[1])
    assert Twin(4096).threads == numba.config.NUMBA_NUM_THREADS and Twin(16).threads == 1
    with pytest.raises(ValueError, match="threads must be in"):
        Twin(8, threads=0)


def test_the_twins_threads_leave_torchs_alone():
    """A one-thread training steps the twin on every core and stays one thread (numba's OpenMP
    layer shares torch's runtime: setting one set the other)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for n in (16, 2048):
            Twin(n).step(np.full((n, 4), C.HOVER_PWM))
            assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


if __name__ == "__main__":
    import json

    print(json.dumps(summary(one_step_errors(int(sys.argv[1]) if len(sys.argv) > 1 else 10_000))))
