"""The firmware's cascaded PID (controller.py) as agents that fly from an observation: the
evaluations' classical baseline and the learner's demonstrator.

An agent maps a batch of observations (policy.observation's layouts, read through the
layout's names: the one import of the companion's room here, a table of slices) to a batch
of actions in [-1, 1] by the one inverse map of the action->PWM law.  ``reset(index, env)``
starts a new episode in slot ``index``; ``act(obs, envs)`` may read each env's setpoint
(``env.unwrapped``: target, its velocity and yaw), so any Gymnasium wrapper may sit in between.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from firmware_bridge.controller import DEFAULT_GAINS, CascadedController
from flightsim import constants as C
from flightsim.frames import (
    euler_from_rotation_rows,
    euler_to_quaternion,
    quaternion_to_euler,
    rotation_rows_from_quaternion,
)
from flightsim.rigid_body import predict
from policy.observation import HISTORY_STEPS, OBSERVATION_SIZES
from policy.observation import OBSERVATION_LAYOUT as L

ROTATION = L["rotation_matrix"]


class PidAgent:
    """The firmware's cascaded controller as an agent (PWM -> action by the one inverse map).

    It flies from what the observation says (position, attitude, rates, velocity: sensor noise
    reaches it as it reaches the policy) and the setpoint (target, its velocity and yaw), read
    from the unwrapped environment, so any Gymnasium wrapper may sit in between.
    """

    name = "pid"

    def __init__(self, gains=None):
        self._gains = gains or DEFAULT_GAINS
        self._make = lambda: CascadedController(gains=self._gains)
        self._ctl: dict[int, object] = {}

    def reset(self, index: int, env) -> None:
        ctl = self._ctl.get(index) or self._make()
        ctl.reset()
        self._ctl[index] = ctl

    def act(self, obs: np.ndarray, envs: list, slots: list[int] | None = None) -> np.ndarray:
        out = np.zeros((len(envs), 4), dtype=np.float32)
        for i, env in enumerate(envs):
            base = env.unwrapped
            o = np.asarray(obs[i], dtype=np.float64)
            target = base.target_ned
            euler = euler_from_rotation_rows(o[ROTATION])
            ctl = self._ctl[slots[i] if slots else i]
            pwm = ctl.update(o[L["relative_position_ned"]] + target, o[L["velocity_ned"]], euler, o[L["body_rates"]],
                             target, base.target_velocity_ned, target_yaw_rad=base.target_yaw_rad)
            out[i] = C.pwm_to_action(pwm)
        return out


class ObservationPidAgent:
    """The cascaded PID flying from the ``general`` observation alone: no state of its own.

    Its velocity and rate integrators are off; the observation's integral of the position error
    (policy.observation: conditional, clipped) takes their place.  Horizontally it is an I term
    of the position loop (``position_i`` times the integral off the velocity command); vertically
    it scales the collective (the mass the cascade computes its thrust for, by ``collective_i``
    per m*s), not the vertical acceleration command: an acceleration offset would also shrink the
    thrust the tilt is computed from, so a 20 % lighter vehicle would see a 25 % higher lateral
    loop gain (measured: a 0.06-0.09 m limit cycle).  Its action is a function of what a learner
    sees, so a clone of it can be exact (a clone of the firmware's PID cannot: its labels depend
    on integrator states no observation holds).
    """

    name = "observation-pid"
    observation = "general"

    def __init__(self, gains=None, position_i=(1.0, 1.0, 0.0), collective_i: float = 0.8):
        self.gains = dataclasses.replace(gains or DEFAULT_GAINS, vel_i=(0.0, 0.0, 0.0), rate_i=(0.0, 0.0, 0.0))
        self.position_i = np.asarray(position_i, dtype=np.float64)
        self.collective_i = float(collective_i)
        self._ctl = CascadedController(gains=self.gains)

    def reset(self, index: int, env) -> None:
        pass

    def action(self, obs: np.ndarray) -> np.ndarray:
        """One observation (30 values) -> its action in [-1, 1]."""
        o = np.asarray(obs, dtype=np.float64)
        euler = euler_from_rotation_rows(o[ROTATION])
        sin_e, cos_e = o[L["heading_error_sin_cos"]]
        integral = o[L["position_error_integral"]]
        feed_forward = o[L["target_velocity_ned"]] - self.position_i * integral
        self._ctl.reset()  # zero integrators, no held heading: the same output for the same input
        self._ctl.mass_kg = C.MASS_KG * (1.0 + self.collective_i * integral[2])  # above the target: lighter
        pwm = self._ctl.update(o[L["relative_position_ned"]], o[L["velocity_ned"]], euler, o[L["body_rates"]],
                               np.zeros(3), feed_forward, target_yaw_rad=euler[2] + math.atan2(sin_e, cos_e))
        return C.pwm_to_action(pwm)

    def act(self, obs: np.ndarray, envs: list, slots: list[int] | None = None) -> np.ndarray:
        if obs.shape[1] not in (OBSERVATION_SIZES["general"], OBSERVATION_SIZES["history"]):
            raise ValueError(f"the observation PID reads the 'general' observation ({OBSERVATION_SIZES['general']} "
                             f"values, or 'history', which begins with them), got {obs.shape[1]}")
        return np.array([self.action(o) for o in obs], dtype=np.float32)


BEST_CLASSICAL_GAINS = {name: getattr(DEFAULT_GAINS, name) for name in ("pos_p", "vel_p", "max_tilt_rad")}
"""The best classical controller's outer loops (retuned for the general task: a fast vertical
velocity loop for the sine's climbs), as tuned for the ``general`` recipe's demonstrator
(training.sac_config.RECIPES["general"]); the firmware's own since issue #23 (DEFAULT_GAINS)."""
BEST_CLASSICAL_POSITION_I = (1.0, 1.0, 0.0)
BEST_CLASSICAL_COLLECTIVE_I = 0.8


def best_classical_agent() -> ObservationPidAgent:
    """The best classical controller this project has: the observation PID with its feed-forward,
    integral and :data:`BEST_CLASSICAL_GAINS` (the ``general`` recipe's teacher).  Every
    evaluation table shows it beside the firmware's PID."""
    agent = ObservationPidAgent(DEFAULT_GAINS,
                                BEST_CLASSICAL_POSITION_I, BEST_CLASSICAL_COLLECTIVE_I)
    agent.name = "best classical"
    return agent


class PredictorPidAgent:
    """The best classical controller for a known action delay: a Smith predictor in front of it.

    With ``delay_steps`` of delay the action chosen now reaches the motors ``delay_steps`` steps
    later, after the ones already sent.  The ``history`` observation holds those (the previous
    action and the ones before it, the actions sent), so the state they will lead to is predicted
    with the rigid body of :mod:`flightsim.rigid_body` (the one model the companion's plan uses),
    the target moved on by its velocity, and the best classical controller flies that state.
    Like the observation PID it keeps no state of its own: its action is a function of the
    observation (and the delay it is built for), so a learner can clone it exactly.
    """

    observation = "history"

    def __init__(self, delay_steps: int, base: ObservationPidAgent | None = None):
        if not isinstance(delay_steps, int) or not 0 <= delay_steps <= HISTORY_STEPS + 1:
            raise ValueError(f"the predictor reads the sent actions of the 'history' observation: delay_steps "
                             f"must be an integer in [0, {HISTORY_STEPS + 1}], got {delay_steps!r}")
        self.delay_steps = delay_steps
        self.base = base or best_classical_agent()
        self.name = f"best classical + predictor ({delay_steps} step{'s' if delay_steps != 1 else ''})"

    def reset(self, index: int, env) -> None:
        pass

    def pending_actions(self, obs: np.ndarray) -> np.ndarray:
        """The actions the motors fly before this step's, oldest first (delay_steps x 4)."""
        sent = np.concatenate([obs[L["previous_action"]], obs[L["action_history"]]]).reshape(-1, 4)  # newest first
        return sent[:self.delay_steps][::-1]

    def predicted_observation(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` as it will be when this step's action reaches the motors."""
        o = np.array(obs, dtype=np.float64)
        if self.delay_steps == 0:
            return o
        rel = o[L["relative_position_ned"]]
        q0 = euler_to_quaternion(*euler_from_rotation_rows(o[ROTATION]))
        pos, vel, quat, rates = tuple(rel), tuple(o[L["velocity_ned"]]), q0, tuple(o[L["body_rates"]])
        for action in self.pending_actions(o):
            pos, vel, quat, rates = predict(pos, vel, quat, rates, C.action_to_pwm_values(action))
        yaw_change = quaternion_to_euler(quat)[2] - quaternion_to_euler(q0)[2]
        sin_e, cos_e = o[L["heading_error_sin_cos"]]
        heading_error = math.atan2(sin_e, cos_e) - yaw_change
        target_moved = self.delay_steps * C.CONTROL_DT_S * o[L["target_velocity_ned"]]
        o[L["relative_position_ned"]] = np.asarray(pos) - target_moved
        o[ROTATION] = rotation_rows_from_quaternion(quat)
        o[L["velocity_ned"]] = vel
        o[L["body_rates"]] = rates
        o[L["heading_error_sin_cos"]] = (math.sin(heading_error), math.cos(heading_error))
        return o

    def action(self, obs: np.ndarray) -> np.ndarray:
        return self.base.action(self.predicted_observation(obs))

    def act(self, obs: np.ndarray, envs: list, slots: list[int] | None = None) -> np.ndarray:
        if obs.shape[1] != OBSERVATION_SIZES["history"]:
            raise ValueError(f"the predictor reads the 'history' observation ({OBSERVATION_SIZES['history']} values), "
                             f"got {obs.shape[1]}")
        return np.array([self.action(o) for o in obs], dtype=np.float32)


CLASSICAL_CONTROLLERS = ("best-classical", "pid", *(f"predictor-{n}" for n in range(1, HISTORY_STEPS + 2)))
"""The classical controllers by name: the best one this project has, the firmware's cascaded PID,
and the best one behind the predictor for an action delay of 1 to 5 control steps."""


def classical_agent(name: str):
    """The agent of a name in :data:`CLASSICAL_CONTROLLERS` (ValueError naming the valid ones)."""
    if name == "pid":
        return PidAgent()
    if name == "best-classical":
        return best_classical_agent()
    if name in CLASSICAL_CONTROLLERS:
        return PredictorPidAgent(int(name.removeprefix("predictor-")))
    raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CLASSICAL_CONTROLLERS)}")
