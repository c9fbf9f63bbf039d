"""How far the best classical controller is from what full knowledge can fly (docs/results.md,
"Where the mean distance goes"; issue #23's margins): an oracle that plans on exact copies of
the twin's vehicles (true state, true model, the action delay it knows) and flies the 216 starts
in the twin's own environment, which measures them.

For the first ``--switch`` control steps it is sampling model-predictive control (MPPI, Williams
et al. 2017, kept greedy): each step it rolls out ``--samples`` perturbations of its plan over
``--horizon`` steps on ``flightsim.twin.Twin.copy_from`` copies, ``--iters`` times with the
noise halved each time, scores each by the distance to the target summed over the horizon (the
last step weighted ``--terminal``; leaving 6.5 m or touching the floor scores 10 m a step),
flies the first action of their weighted mean and shifts the plan.  The plan starts as the best
classical controller's own flight (recorded first), so sample 0 is that flight.  The noise is in
the mixer's basis (collective, roll, pitch, yaw), held over ``--knot`` steps.  After the switch
the best classical controller flies on, from its observation.  Not a controller: it needs the
true state and model, and ~5 × 10^4 simulated steps per vehicle and control step.

``python -m training.oracle_mpc --error "delay 1 step"`` (about 4 minutes on the 2-core
host; ``--paths 1.5 --switch 100000`` 20 s); ``--replay`` flies the recorded flight back (the
teacher's figures, to the last digit).
"""

import argparse
import json
import time

import numpy as np

from firmware_bridge.controller import MIXER
from firmware_bridge.pid_agents import best_classical_agent
from flightsim import constants as C
from flightsim.paper import PATHS, TARGET_NED, trajectory
from flightsim.twin import Twin
from training import evaluate as E
from training.protocols import TRAJECTORY_ABORT_DISTANCE_M, robustness_start_states, trajectory_start_state
from training.twin_env import TwinGoToTargetVectorEnv

MIX = 0.5 * np.sign(MIXER)
"""Rows: collective, roll, pitch and yaw as four motor actions: the signs of the firmware's mixer
(firmware_bridge.controller.MIXER: thrust on the right rolls left, in front pitches up)."""


class Recorder:
    """An agent that flies ``agent`` and keeps each vehicle's actions."""

    def __init__(self, agent, n: int, steps: int):
        self.agent, self.observation, self.name = agent, agent.observation, agent.name
        self.actions = np.zeros((n, steps, C.ACTION_SIZE))
        self.t = np.zeros(n, dtype=int)

    def reset(self, index: int, env) -> None:
        self.agent.reset(index, env)

    def act(self, obs, envs, slots=None):
        out = self.agent.act(obs, envs, slots)
        for k, s in enumerate(slots):
            if self.t[s] < self.actions.shape[1]:
                self.actions[s, self.t[s]] = out[k]
                self.t[s] += 1
        return out


def flight_as_plan(agent, starts, episodes, steps: int, horizon: int) -> tuple[np.ndarray, list]:
    """``agent``'s own flight of each start on the twin as a plan to start from: its ``steps``
    actions, the last held ``horizon`` more; and the flight's episode results."""
    rec = Recorder(agent, len(starts), steps)
    flown = E.run_episodes_on_twin(rec, [E.EpisodeSpec(s, dict(e)) for s, e in zip(starts, episodes, strict=True)])
    return np.concatenate([rec.actions, np.repeat(rec.actions[:, -1:], horizon, 1)], 1), flown


def improve_plan(plan: np.ndarray, twin: Twin, rollouts: Twin, in_flight: list[np.ndarray], step: int,
                 targets: np.ndarray, abort_m: np.ndarray, a: argparse.Namespace,
                 rng: np.random.Generator) -> np.ndarray:
    """MPPI's iterations at one control step: ``plan`` ((n, horizon, 4) actions from this step
    on, the commands already ``in_flight`` before them) improved on ``rollouts`` (``a.samples``
    copies of each of ``twin``'s n vehicles); ``targets`` (n, >= step + delay + horizon + 1, 3)
    the target after each step, ``abort_m`` each vehicle's termination distance."""
    n, H = plan.shape[:2]
    K = rollouts.n // n
    knots = np.arange(H) // a.knot
    abort = np.repeat(abort_m, K)
    for it in range(a.iters):
        rollouts.copy_from(twin, K)
        z = rng.normal(0.0, a.sigma * 0.5 ** it, (n, K, knots[-1] + 1, C.ACTION_SIZE))
        z[:, 0] = 0.0
        candidates = np.clip(plan[:, None] + (z @ MIX)[:, :, knots], -1.0, 1.0)
        for sent in in_flight:
            rollouts.step(C.action_to_pwm(np.repeat(sent, K, axis=0)))
        cost, out = np.zeros(n * K), np.zeros(n * K, dtype=bool)
        for h in range(H):
            rollouts.step(C.action_to_pwm(candidates[:, :, h].reshape(n * K, C.ACTION_SIZE)))
            when = min(step + len(in_flight) + h + 1, targets.shape[1] - 1)
            d = np.linalg.norm(rollouts.pos.T - np.repeat(targets[:, when], K, axis=0), axis=1)
            out |= (d > abort) | (rollouts.ground_clearance_m() <= 0.0)
            cost += (a.terminal if h == H - 1 else 1.0) * np.where(out, 10.0, d)
        cost = np.where(np.isfinite(cost), cost, 1e9).reshape(n, K)
        excess = cost - cost.min(1, keepdims=True)
        w = np.exp(-excess / (a.temperature * (excess.std(1, keepdims=True) + 1e-12)))
        plan = np.einsum("nk,nkha->nha", w / w.sum(1, keepdims=True), candidates)
    return plan


def add_planner_arguments(p: argparse.ArgumentParser) -> None:
    """The planner's settings (``improve_plan`` reads them), for this script and the DAgger's."""
    p.add_argument("--samples", type=int, default=512, help="rolled-out perturbations of the plan per vehicle")
    p.add_argument("--horizon", type=int, default=25, help="control steps planned ahead")
    p.add_argument("--iters", type=int, default=4, help="MPPI iterations a control step, the noise halved each")
    p.add_argument("--sigma", type=float, default=0.05, help="the first iteration's noise, in the mixer's basis")
    p.add_argument("--knot", type=int, default=3, help="control steps each noise sample is held")
    p.add_argument("--temperature", type=float, default=0.01, help="of the weights, in cost standard deviations")
    p.add_argument("--terminal", type=float, default=5.0, help="the horizon's last step's weight in the cost")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--error", default="nominal", help="a training.evaluate.model_errors() name")
    p.add_argument("--paths", type=float, default=None, metavar="SPEED",
                   help="fly the moving targets (line, square, sine) at this speed instead of the 216 starts")
    add_planner_arguments(p)
    p.add_argument("--switch", type=int, default=40, help="control steps of planning, then the teacher")
    p.add_argument("--starts", type=int, default=216, help="the first this many of the 216")
    p.add_argument("--replay", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    perturbations = E.model_errors()[a.error]
    if a.paths is None:
        starts = robustness_start_states()[:a.starts]
        episodes = [{**E.PAPER_EPISODE, "perturbations": perturbations}] * len(starts)
        paths = [np.repeat(np.array([TARGET_NED]), E.PAPER_EPISODE["max_steps"] + 1, axis=0)] * len(starts)
    else:
        trajs = [trajectory(name, a.paths) for name in PATHS]
        starts = [trajectory_start_state(t) for t in trajs]
        episodes = [{"target_path_ned": t.positions_ned, "target_velocity_ned": t.velocities_ned, "max_steps": t.steps,
                     "termination_distance_m": TRAJECTORY_ABORT_DISTANCE_M, "perturbations": perturbations}
                    for t in trajs]
        paths = [t.positions_ned for t in trajs]
    n, K, H = len(starts), a.samples, a.horizon
    T = max(e["max_steps"] for e in episodes)
    # the target after each step of the longest flight and a horizon beyond (the last point held)
    targets = np.stack([np.concatenate([path, np.repeat(path[-1:], T + H + 2 - len(path), 0)])[:T + H + 2]
                        for path in paths])
    teacher = best_classical_agent()
    plan_of_flight, taught = flight_as_plan(teacher, starts, episodes, T, H)

    env = TwinGoToTargetVectorEnv(n, observation=teacher.observation)
    obs, _ = env.reset(seed=0, options={"start_states": starts, "vehicles": [dict(e) for e in episodes]})
    rollouts = Twin(n * K)
    rng = np.random.default_rng(a.seed)
    plan = plan_of_flight[:, :H].copy()
    in_flight = [np.zeros((n, C.ACTION_SIZE))] * perturbations.action_delay_steps  # the link starts at zero
    abort = np.array([e['termination_distance_m'] for e in episodes])
    dists: list[list[float]] = [[] for _ in range(n)]
    live = np.ones(n, dtype=bool)
    survived = np.zeros(n, dtype=bool)
    t0 = time.perf_counter()
    for step in range(T):
        planning = not a.replay and step < a.switch
        if planning:
            plan = improve_plan(plan, env.twin, rollouts, in_flight, step, targets, abort, a, rng)
        if planning or a.replay:
            action = plan[:, 0].astype(np.float32)
        else:
            action = teacher.act(obs, None, list(range(n)))
        if in_flight:
            in_flight = in_flight[1:] + [action.astype(np.float64)]
        nxt = min(step + H + 1, T + H - 1)
        plan = (np.concatenate([plan[:, 1:], plan_of_flight[:, nxt:nxt + 1]], 1) if not a.replay
                else plan_of_flight[:, step + 1:step + 1 + H])
        obs, _, term, trunc, info = env.step(action)
        for i in np.flatnonzero(live):
            dists[i].append(float(info["distance_m"][i]))
        survived |= live & trunc
        live &= ~(term | trunc)
    res = [E.EpisodeResult(survived=bool(ok), steps=len(d), distances=np.array(d), eval_return=0.0)
           for d, ok in zip(dists, survived, strict=True)]
    print(json.dumps({
        "args": vars(a), "wall_s": round(time.perf_counter() - t0, 1),
        **{who: {**E.episodes_summary(r), "each_mean_distance_m": [e.mean_distance_m for e in r] if a.paths else None}
           for who, r in (("best_classical", taught), ("oracle", res))},
    }))


if __name__ == "__main__":
    main()
