"""The twin on the floor against JSBSim: its contacts' friction (JSBSim's solver, flightsim/twin.py's
``_floor``) through crashes, resting, sliding and take-off, each a seeded set flown on both models
from the same starts (tests/test_twin.py has the landings and :func:`tests.test_twin.fly_both`).

``python -m tests.test_twin_floor`` prints each set's figures (max / p99 over its steps in contact).
"""

from __future__ import annotations

import json

import numpy as np

from flightsim import constants as C
from flightsim.aircraft import aircraft_xml
from flightsim.model import ArDroneModel, state_at
from flightsim.twin import MU_DYNAMIC, MU_STATIC, Twin
from tests.test_twin import check, first_contact, fly_both, summary

_REST_Z_M = -C.LANDING_LEG_DROP_M + 0.007
"""The CG's height resting on the legs (each compressed ~7 mm)."""


def crashes(n: int = 200, steps: int = 20):
    """Fast, tilted impacts with sideways velocity: 0.2-0.5 m up, sinking at 1-4 m/s, +-3 m/s
    across, tilted up to 1.2 rad, spinning at up to 3 rad/s, any PWM below 80."""
    rng = np.random.default_rng(3)
    pos = np.c_[rng.uniform(-1, 1, (n, 2)), -rng.uniform(0.2, 0.5, n)]
    vel = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(1.0, 4.0, n)]
    euler = np.c_[rng.uniform(-1.2, 1.2, (n, 2)), rng.uniform(-3, 3, n)]
    rates, pwm0, cmd = rng.uniform(-3, 3, (n, 3)), rng.uniform(0, 80, (n, 4)), rng.uniform(0, 80, (steps, n, 4))
    return pos, euler, vel, rates, pwm0, cmd


def _on_the_legs(rng, n: int, steps: int, speed: tuple[float, float] = (0.0, 0.0)):
    """n vehicles at rest height, any heading, (nearly) level, moving across at ``speed`` m/s,
    their motors idle (PWM 0-20, held)."""
    pos = np.c_[rng.uniform(-1, 1, (n, 2)), np.full(n, _REST_Z_M)]
    euler = np.c_[rng.uniform(-0.02, 0.02, (n, 2)) * (speed[1] == 0.0), rng.uniform(-3, 3, n)]
    heading, s = rng.uniform(-np.pi, np.pi, n), rng.uniform(*speed, n)
    vel = np.c_[s * np.cos(heading), s * np.sin(heading), np.zeros(n)]
    pwm0 = rng.uniform(0, 20, (n, 4))
    return pos, euler, vel, np.zeros((n, 3)), pwm0, np.repeat(pwm0[None], steps, axis=0)


def resting(n: int = 50, steps: int = 40):
    """2 s on the legs, slightly tilted, idle motors (their yaw torque held by static friction)."""
    return _on_the_legs(np.random.default_rng(4), n, steps)


def sliding(n: int = 50, steps: int = 40):
    """2 s on the legs from 0.3-3 m/s across: slides to a stop on dynamic friction."""
    return _on_the_legs(np.random.default_rng(5), n, steps, (0.3, 3.0))


def take_off(n: int = 50, steps: int = 40):
    """1 s at rest with PWM 0, then 1 s at 90-100 PWM: lifts off and climbs."""
    rng = np.random.default_rng(6)
    pos, euler, vel, rates, _, _ = _on_the_legs(rng, n, steps)
    cmd = np.zeros((steps, n, 4))
    cmd[steps // 2:] = rng.uniform(90, 100, (n, 4))
    return pos, euler, vel, rates, np.zeros((n, 4)), cmd


def test_the_contacts_friction_is_the_aircrafts():
    xml = aircraft_xml()
    assert xml.count(f"<static_friction>{MU_STATIC}</static_friction>") == 8
    assert xml.count(f"<dynamic_friction>{MU_DYNAMIC}</dynamic_friction>") == 8


# Crashes, steps in contact (max / p99): without friction position 4.8 / 2.9 m, velocity 6.6 / 5.5
# m/s, attitude 3.1 / 3.1 rad, rates 26 / 17 rad/s (the impact step alone: 9.5 / 8.4 rad/s, where
# JSBSim's friction holds the contact points); with it 9.5e-6 / 1.4e-6 m, 9.6e-5 / 9.6e-6 m/s,
# 6.3e-5 / 6.1e-6 rad, 6.6e-4 / 7.4e-5 rad/s, the impact step 4.3e-8 / 1.9e-8 m, 6.3e-7 / 5.2e-7
# m/s, 1.8e-7 / 1.6e-7 rad, 4.3e-6 / 2.6e-6 rad/s.  Over a second of bouncing and tumbling the
# twin's rounding-level differences grow (the worst ~1.5x a step); the contact agrees on 99.97 %.
CRASH_BOUNDS = {"position_m": (2e-5, 3e-6), "velocity_mps": (2e-4, 2e-5), "attitude_rad": (1.5e-4, 1.2e-5),
                "rates_radps": (1.3e-3, 1.5e-4)}
CRASH_IMPACT_BOUNDS = {"position_m": (1e-7, 4e-8), "velocity_mps": (1.5e-6, 1e-6), "attitude_rad": (4e-7, 3e-7),
                       "rates_radps": (1e-5, 6e-6)}
# One control step from each state the crashes pass through in contact (JSBSim's, the CG above the
# floor: 1,755 states), both models reset there: without friction velocity 2.1 / 1.5 m/s, rates
# 14 / 6.4 rad/s; with it position 3.6e-8 / 4.7e-9 m, velocity 3.1e-6 / 1.8e-7 m/s, attitude
# 1.1e-7 / 3.5e-8 rad, rates 8.3e-6 / 1.4e-6 rad/s.  The residual is where the twin's rounding
# (1e-7) puts a contact across one of JSBSim's thresholds -- a sweep's change below 1e-5 lbf ends
# the solver, a point sliding below 1e-3 ft/s holds statically -- and the friction differs by
# about that tolerance (4e-5 N: ~1e-5 rad/s over a step).
CONTACT_STEP_BOUNDS = {"position_m": (1e-7, 1.2e-8), "velocity_mps": (6e-6, 4e-7), "attitude_rad": (2.5e-7, 7e-8),
                       "rates_radps": (1.6e-5, 3e-6)}


def test_crashes_through_the_floor_as_jsbsim():
    start = crashes()
    errors, ref, got = fly_both(*start)
    assert (ref == got).mean() >= 0.999  # measured: 0.99975 (0.80 without friction)
    check(errors, ref | got, CRASH_BOUNDS)
    check(errors, first_contact(ref), CRASH_IMPACT_BOUNDS)
    # one step from the states JSBSim passes through in contact
    pos, euler, vel, rates, pwm0, cmd = start
    model = ArDroneModel()
    states, commands = [], []
    for i in range(len(pos)):
        model.reset(state_at(pos[i], euler[i], vel[i], rates[i], pwm0[i]))
        for k in range(cmd.shape[0] - 1):
            model.step_unchecked(list(cmd[k, i]))
            s = model.raw_state()
            if model.on_ground() and s[2] <= 0.0:  # a reset needs the CG above the floor
                states.append(s)
                commands.append((cmd[k, i], cmd[k + 1, i]))
    s, c = np.array(states), np.array(commands)
    errors, _, _ = fly_both(s[:, 0:3], s[:, 6:9], s[:, 3:6], s[:, 9:12], c[:, 0], c[None, :, 1])
    assert len(s) > 1000
    check(errors, np.ones((1, len(s)), dtype=bool), CONTACT_STEP_BOUNDS)


# Resting, 2 s: without friction position 3.9e-2 / 2.8e-2 m, velocity 3.8e-2 / 3.0e-2 m/s, attitude
# 3.1 / 2.9 rad (the idle motors' yaw torque spins it), rates 4.8 / 3.8 rad/s; with it 1.2e-7 /
# 8.9e-8 m, 7.1e-6 / 1.0e-7 m/s, 1.5e-7 / 2.0e-8 rad, 1.9e-5 / 1.8e-7 rad/s.  The p99 is the air's
# parity; the max is one vehicle settling onto its legs over the first three steps, then back to
# 1e-8: four legs' static friction is 8 multipliers for 3 degrees of freedom, where the solver's
# stopping point (not its solution) sets the forces, and the twin's rounding moves that point.
RESTING_BOUNDS = {"position_m": (2.5e-7, 1.5e-7), "velocity_mps": (1.5e-5, 2.5e-7), "attitude_rad": (3e-7, 5e-8),
                  "rates_radps": (4e-5, 4e-7)}


def test_resting_on_the_floor_as_jsbsim():
    errors, ref, got = fly_both(*resting())
    assert ref.all() and got.all()
    check(errors, ref, RESTING_BOUNDS)


# Sliding, 2 s: without friction position 4.7 / 4.0 m (it never stops), velocity 3.0 / 3.0 m/s,
# attitude 3.1 / 2.6 rad, rates 5.6 / 3.3 rad/s; with it 1.3e-7 / 1.3e-7 m, 6.4e-7 / 1.9e-7 m/s,
# 1.4e-7 / 1.4e-7 rad, 9.1e-7 / 5.0e-7 rad/s.
SLIDING_BOUNDS = {"position_m": (3e-7, 2.5e-7), "velocity_mps": (1.5e-6, 4e-7), "attitude_rad": (2.5e-7, 2.5e-7),
                  "rates_radps": (2.5e-6, 1e-6)}


def test_sliding_to_a_stop_as_jsbsim():
    errors, ref, got = fly_both(*sliding())
    assert ref.all() and got.all()
    check(errors, ref, SLIDING_BOUNDS)


# Take-off, the steps on the floor: without friction position 1.9e-3 / 1.7e-3 m, velocity 1.9e-2 /
# 1.5e-2 m/s, attitude 1.3e-3 / 1.1e-3 rad, rates 3.9e-2 / 3.3e-2 rad/s; with it 4.4e-9 / 4.2e-9 m,
# 1.5e-7 / 8.6e-8 m/s, 9.3e-9 / 7.5e-9 rad, 2.5e-7 / 1.0e-7 rad/s.  The whole run, climbing ~7 m
# in the last second: 3.5e-6 / 2.6e-6 m, 8.7e-6 / 7.3e-6 m/s, 7.4e-7 / 6.3e-7 rad, 2.5e-7 / 1.6e-7
# rad/s (without: 1.4e-2 m, 5.3e-2 m/s, 1.2e-2 rad, 3.9e-2 rad/s) -- the air's parity at full
# thrust over 20 steps.
TAKE_OFF_GROUND_BOUNDS = {"position_m": (1e-8, 1e-8), "velocity_mps": (3e-7, 2e-7), "attitude_rad": (2e-8, 1.5e-8),
                          "rates_radps": (5e-7, 2.5e-7)}
TAKE_OFF_BOUNDS = {"position_m": (7e-6, 5e-6), "velocity_mps": (1.6e-5, 1.4e-5), "attitude_rad": (1.5e-6, 1.2e-6),
                   "rates_radps": (5e-7, 4e-7)}


def test_taking_off_from_the_floor_as_jsbsim():
    start = take_off()
    errors, ref, got = fly_both(*start)
    assert np.array_equal(ref, got) and ref[: start[-1].shape[0] // 2].all() and not ref[-1].any()
    check(errors, ref, TAKE_OFF_GROUND_BOUNDS)
    check(errors, np.ones_like(ref), TAKE_OFF_BOUNDS)


def test_a_reset_forgets_the_friction():
    """A vehicle reset where it rests starts its solver from zero, as a JSBSim reset does."""
    twin = Twin(2)
    pos, euler, vel, rates, pwm0, cmd = resting(2, 1)
    q = [state_at(pos[i], euler[i]).quaternion_wxyz for i in range(2)]
    twin.reset([0, 1], pos, vel, q, rates, pwm0)
    twin.step(cmd[0])
    assert np.abs(twin._friction).max() > 0.0
    twin.reset([1], pos[1:], vel[1:], q[1:], rates[1:], pwm0[1:])
    fresh = Twin(1)
    fresh.reset([0], pos[1:], vel[1:], q[1:], rates[1:], pwm0[1:])
    assert np.array_equal(twin._friction[1], fresh._friction[0]) and np.abs(twin._friction[0]).max() > 0.0


if __name__ == "__main__":
    for name, make in (("crashes", crashes), ("resting", resting), ("sliding", sliding), ("take_off", take_off)):
        errors, ref, got = fly_both(*make())
        print(name, json.dumps({"contact": summary({k: v[ref | got] for k, v in errors.items()}),
                                "impact": summary({k: v[first_contact(ref)] for k, v in errors.items()}),
                                "all": summary(errors)}))
