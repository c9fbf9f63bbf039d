"""The ONE observation builder, called by the training environment and the flying companion.

Two named, versioned layouts; an actor file records the one it expects
(``metadata["observation"]``) and loading it against another is an error.

``paper`` (22 float32 values, the paper's reference code):
  [0:3]   drone position minus target position, NED metres
  [3:12]  body(FRD)->world(NED) rotation matrix, row-major
  [12:15] body rates p, q, r (FRD, rad/s)
  [15:18] velocity, NED m/s
  [18:22] previous action in [-1, 1] (motor order of flightsim.constants)

``general`` (30 values): the paper's 22 first, then what a flying stack knows:
  [22:25] target velocity, NED m/s (feed-forward of a moving target; 0 for a fixed one)
  [25:27] heading error to the target yaw, (sin, cos) of (target yaw - yaw)
  [27:30] integral of the position error (drone - target), m*s, clipped to
          +-INTEGRAL_LIMIT_M_S per axis: what removes a steady offset under model error.
          It accumulates only within INTEGRAL_ZONE_M of the target and decays by
          INTEGRAL_DECAY per step outside it (version 2: version 1 integrated everywhere and
          arrived at the target wound up), and restarts from zero when this controller takes
          over (a new episode; a handover from the baseline).

``history`` (46 values, version 1): the general 30 first, then
  [30:46] the actions sent HISTORY_STEPS steps before the previous one, most recent first
          (steps t-2 ... t-5; with ``previous_action`` the last 250 ms of commands): what a
          controller needs to fly through an action delay (up to 150 ms) and the motors' lag
          -- the commands still in flight.  Zeros at an episode's start; at a handover the
          actions the vehicle reported flying.

:class:`ObservationBuilder` keeps the state both callers must keep alike (previous action,
integral); :func:`build_observation` is the stateless core.
"""

from __future__ import annotations

import math

import numpy as np

from flightsim.constants import CONTROL_DT_S  # the integral's time step: one control period

INTEGRAL_LIMIT_M_S = 0.5
INTEGRAL_ZONE_M = 0.5
"""The integral accumulates only this close to the target (conditional integration, as a PID's
anti-wind-up): the approach from far away leaves it at zero."""
INTEGRAL_DECAY = 0.9
"""Per control step outside the zone the integral shrinks by this factor (a 0.5 s time constant)."""
HISTORY_STEPS = 4
"""``history``: the earlier actions it holds beside ``previous_action`` (5 steps in all, 250 ms:
the 150 ms of delay its training randomises over and the motors' 50 ms lag)."""
OBSERVATION_LAYOUT = {
    "relative_position_ned": slice(0, 3),
    "rotation_matrix": slice(3, 12),
    "body_rates": slice(12, 15),
    "velocity_ned": slice(15, 18),
    "previous_action": slice(18, 22),
    "target_velocity_ned": slice(22, 25),
    "heading_error_sin_cos": slice(25, 27),
    "position_error_integral": slice(27, 30),
    "action_history": slice(30, 30 + 4 * HISTORY_STEPS),
}
"""Part name -> its values: the paper's layout is the parts up to ``previous_action``, the
general one all of them (the slices every reader and the builder below use)."""
OBSERVATION_MEANINGS = {
    "relative_position_ned": "drone position minus target position, NED, m",
    "rotation_matrix": "body(FRD)->world(NED) rotation matrix, row-major: R[i][j] at start + 3*i + j",
    "body_rates": "body rates p, q, r, FRD, rad/s",
    "velocity_ned": "velocity, NED, m/s",
    "previous_action": "the action flown the previous control step, in [-1, 1], motor order",
    "target_velocity_ned": "target velocity, NED, m/s (0 for a fixed target)",
    "heading_error_sin_cos": "(sin, cos) of (target yaw - yaw)",
    "position_error_integral": (f"integral of (drone - target) position, m*s, per axis clipped to "
                                f"+-{INTEGRAL_LIMIT_M_S:g}; accumulates only within {INTEGRAL_ZONE_M:g} m of the "
                                f"target, shrinks by x{INTEGRAL_DECAY:g} per step outside; 0 when this controller "
                                f"takes over"),
    "action_history": (f"the actions sent {HISTORY_STEPS} steps before the previous one, in [-1, 1], most recent "
                       f"first (steps t-2 ... t-{HISTORY_STEPS + 1}), 4 per step in motor order; 0 at an episode's "
                       f"start, the flown actions at a handover"),
}
"""What each part of OBSERVATION_LAYOUT holds, in words (policy.export writes it into exported
files; a test pins that every part has one)."""
_L = OBSERVATION_LAYOUT
OBSERVATION_SIZES = {"paper": _L["previous_action"].stop, "general": _L["position_error_integral"].stop,
                     "history": _L["action_history"].stop}
"""Layout name -> size.  "paper" is the paper's reference-code observation."""
OBSERVATION_VERSIONS = {"paper": 1, "general": 2, "history": 1}
"""Layout name -> version of its definition; an actor records the version it was trained on."""
OBSERVATION_SIZE = OBSERVATION_SIZES["paper"]
"""Size of the paper's layout (kept for the paper-only callers)."""
_PAPER_PARTS = ("relative_position_ned", "rotation_matrix", "body_rates", "velocity_ned", "previous_action")
if [i for k in _PAPER_PARTS for i in range(_L[k].start, _L[k].stop)] != list(range(OBSERVATION_SIZE)):
    raise AssertionError("build_observation writes the paper's parts in one run: keep them in this order")


def observation_size(name: str) -> int:
    if name not in OBSERVATION_SIZES:
        raise ValueError(f"unknown observation layout {name!r}; valid: {sorted(OBSERVATION_SIZES)}")
    return OBSERVATION_SIZES[name]


def build_observation(
    position_ned,
    target_ned,
    rotation_matrix,
    body_rates,
    velocity_ned,
    previous_action,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Assemble the paper's layout (OBSERVATION_SIZE values); ``rotation_matrix`` is 3x3 or 9
    row-major values.  With a longer ``out`` only its first OBSERVATION_SIZE values are written."""
    obs = np.empty(OBSERVATION_SIZE, dtype=np.float32) if out is None else out
    rot = rotation_matrix if len(rotation_matrix) == 9 else np.ravel(rotation_matrix)
    if len(rot) != 9 or len(body_rates) != 3 or len(velocity_ned) != 3 or len(previous_action) != 4:
        raise ValueError("observation parts: 9 rotation, 3 rate, 3 velocity and 4 action values expected")
    # one write of the parts in _PAPER_PARTS order (a write per part cost as much as the rest of a step)
    values = [position_ned[0] - target_ned[0], position_ned[1] - target_ned[1], position_ned[2] - target_ned[2]]
    values.extend(rot)  # extend, not +=: list += ndarray is numpy's elementwise add
    values.extend(body_rates)
    values.extend(velocity_ned)
    values.extend(previous_action.tolist() if isinstance(previous_action, np.ndarray) else previous_action)
    obs[:OBSERVATION_SIZE] = values
    return obs


def heading_error(yaw_rad: float, target_yaw_rad: float) -> tuple[float, float]:
    """(sin, cos) of the heading error (continuous across +-pi)."""
    e = target_yaw_rad - yaw_rad
    return math.sin(e), math.cos(e)


class ObservationBuilder:
    """One control step's observation, with the state a flying controller keeps.

    Per step: :meth:`observe` (the state) -> act -> :meth:`applied` (the action flown).
    Observing the same step again (a re-published state) before :meth:`applied` recomputes
    it from the same committed state.
    """

    def __init__(self, name: str = "paper"):
        self.name = name
        self.size = observation_size(name)
        self.previous_action = np.zeros(4, dtype=np.float32)
        self.history = np.zeros((HISTORY_STEPS, 4), dtype=np.float32)
        """'history': the actions sent before ``previous_action``, most recent first."""
        self.integral = np.zeros(3)
        self._pending_integral = np.zeros(3)
        self.obs = np.zeros(self.size, dtype=np.float32)
        self._history = self.size > _L["position_error_integral"].stop

    def reset(self) -> None:
        """A new episode, or this controller takes over: no previous action, no integral."""
        self.previous_action[:] = 0.0
        self.history[:] = 0.0
        self.restart_integral()

    def take_over(self, flown) -> None:
        """This controller takes over from another: ``flown`` the actions the vehicle flew the
        last ``len(flown)`` steps (oldest first) in place of what this builder was told it applied
        those steps (the last becomes the previous action, the ones before it the history); the
        integral restarts."""
        flown = np.asarray(flown, dtype=np.float32).reshape(-1, 4)
        if len(flown):
            self.previous_action[:] = flown[-1]
            earlier = flown[-2::-1][:HISTORY_STEPS]  # most recent first
            self.history[:len(earlier)] = earlier
        self.restart_integral()

    def restart_integral(self) -> None:
        self.integral[:] = 0.0
        self._pending_integral[:] = 0.0

    def observe(self, position_ned, target_ned, rotation_matrix, body_rates, velocity_ned, yaw_rad: float = 0.0,
                target_velocity_ned=None, target_yaw_rad: float | None = None) -> np.ndarray:
        """The observation of this step (a view into a buffer the next call overwrites)."""
        obs = build_observation(position_ned, target_ned, rotation_matrix, body_rates, velocity_ned,
                                self.previous_action, self.obs)
        if self.size > OBSERVATION_SIZE:
            obs[_L["target_velocity_ned"]] = (0.0, 0.0, 0.0) if target_velocity_ned is None else target_velocity_ned
            obs[_L["heading_error_sin_cos"]] = heading_error(yaw_rad, yaw_rad if target_yaw_rad is None
                                                             else target_yaw_rad)
            err = np.asarray(obs[_L["relative_position_ned"]], dtype=np.float64)
            if float(err @ err) < INTEGRAL_ZONE_M * INTEGRAL_ZONE_M:
                np.clip(self.integral + CONTROL_DT_S * err, -INTEGRAL_LIMIT_M_S, INTEGRAL_LIMIT_M_S,
                        out=self._pending_integral)
            else:
                np.multiply(self.integral, INTEGRAL_DECAY, out=self._pending_integral)
            obs[_L["position_error_integral"]] = self._pending_integral
            if self._history:
                obs[_L["action_history"]] = self.history.ravel()
            # BatchObservationBuilder.observe computes the same, row by row (tests pin the two)
        return obs

    def applied(self, action) -> None:
        """The action flown this step: it is the next observation's previous action."""
        if self._history:
            self.history[1:] = self.history[:-1]
            self.history[0] = self.previous_action
        self.previous_action[:] = action
        self.integral[:] = self._pending_integral

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(previous action, history, integral): what :meth:`restore` puts back (a step redone)."""
        return self.previous_action.copy(), self.history.copy(), self.integral.copy()

    def restore(self, state: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        self.previous_action[:], self.history[:], self.integral[:] = state

    def continue_from(self, other: ObservationBuilder, action) -> None:
        """Take the state ``other`` will have once ``action`` is applied (the next step of a
        one-step prediction), leaving ``other`` as it is."""
        if self._history:
            self.history[1:] = other.history[:-1]
            self.history[0] = other.previous_action
        self.previous_action[:] = action
        self.integral[:] = other._pending_integral


class BatchObservationBuilder:
    """:class:`ObservationBuilder` for N vehicles at once (the vectorised training twin): the same
    layout and state (previous action, integral) per row, computed as arrays.  Its float32 values
    equal N single builders' fed the same float64 states (tests/test_observation.py)."""

    def __init__(self, name: str, n: int):
        self.name = name
        self.size = observation_size(name)
        self.previous_action = np.zeros((n, 4), dtype=np.float32)
        self.history = np.zeros((n, HISTORY_STEPS, 4), dtype=np.float32)
        self.integral = np.zeros((n, 3))
        self._pending_integral = np.zeros((n, 3))
        self._history = self.size > _L["position_error_integral"].stop

    def reset(self, index) -> None:
        """New episodes of the vehicles ``index``: no previous action, no integral."""
        self.previous_action[index] = 0.0
        self.history[index] = 0.0
        self.integral[index] = 0.0
        self._pending_integral[index] = 0.0

    def observe(self, index, position_ned, target_ned, rotation_rows, body_rates, velocity_ned, yaw_rad=None,
                target_velocity_ned=None, target_yaw_rad=None) -> np.ndarray:
        """(k, size) observations of the vehicles ``index`` from (k, 3) positions, targets, rates
        and velocities, (k, 9) row-major rotations, (k,) yaws and target yaws (None: the vehicle's
        yaw) and (k, 3) target velocities (None: fixed targets)."""
        k = len(index)
        obs = np.empty((k, self.size), dtype=np.float32)
        target = np.asarray(target_ned, dtype=np.float64)
        err32 = np.empty((k, 3), dtype=np.float32)
        err32[:] = np.asarray(position_ned, dtype=np.float64) - target  # float64 difference, then rounded
        obs[:, _L["relative_position_ned"]] = err32
        obs[:, _L["rotation_matrix"]] = rotation_rows
        obs[:, _L["body_rates"]] = body_rates
        obs[:, _L["velocity_ned"]] = velocity_ned
        obs[:, _L["previous_action"]] = self.previous_action[index]
        if self.size > OBSERVATION_SIZE:
            obs[:, _L["target_velocity_ned"]] = 0.0 if target_velocity_ned is None else target_velocity_ned
            yaw = np.asarray(yaw_rad, dtype=np.float64)
            e = np.zeros(k) if target_yaw_rad is None else np.asarray(target_yaw_rad, dtype=np.float64) - yaw
            obs[:, _L["heading_error_sin_cos"].start] = np.sin(e)
            obs[:, _L["heading_error_sin_cos"].start + 1] = np.cos(e)
            err = err32.astype(np.float64)
            near = np.einsum("ij,ij->i", err, err) < INTEGRAL_ZONE_M * INTEGRAL_ZONE_M
            integral = self.integral[index]
            pending = np.where(near[:, None],
                               np.clip(integral + CONTROL_DT_S * err, -INTEGRAL_LIMIT_M_S, INTEGRAL_LIMIT_M_S),
                               integral * INTEGRAL_DECAY)
            self._pending_integral[index] = pending
            obs[:, _L["position_error_integral"]] = pending
            if self._history:
                obs[:, _L["action_history"]] = self.history[index].reshape(k, HISTORY_STEPS * 4)  # k may be 0
        return obs

    def applied(self, index, actions) -> None:
        """The actions flown this step by the vehicles ``index``."""
        if self._history:
            h = self.history[index]
            h[:, 1:] = h[:, :-1].copy()
            h[:, 0] = self.previous_action[index]
            self.history[index] = h
        self.previous_action[index] = actions
        self.integral[index] = self._pending_integral[index]
