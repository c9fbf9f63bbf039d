"""Can a network fly what the oracle flies? (docs/results.md, "What full knowledge flies"; issue
#23's nominal mean; the start of the 'oracle' policy, policy/weights/oracle_clone.) DAgger (Ross,
Gordon & Bagnell 2011) with ``training.oracle_mpc``'s planner as the expert: round 0 the oracle
flies ``--starts`` random starts of the paper's training distribution
(training.env.sample_paper_start; not the 216), later rounds the network; every state is labelled
with the planner's action in an episode's first ``--switch`` steps and the best classical
controller's after (the oracle hands over to it there too), and after each round the network (the
``history`` observation, ``--hidden``) is fitted to all labels so far. Each round's network then
flies the 216 starts alone on the twin, beside the best classical controller. ``--delays 0 1 2``
shares a round's starts out over action delays: the planner plans with the commands already in
flight, and a delayed flight's plan starts from, and its states after the switch are labelled by,
the ``--init`` network (the best classical controller does not survive two steps of delay); each
round's network then also flies the 216 with each nonzero delay. ``--yaw-steps N`` adds N flights
a round of issue #11's yaw step (hovering on the target, level, any heading, a target yaw drawn
anywhere), every state labelled by the best classical controller, which turns in place (the 90°
step in 1.0 s, 0.2 mm from the target): the planner's cost has no heading in it.
``--path-flights N`` adds N flights a round after a moving target (one of the paper's paths, a
random speed of 0.2-2 m/s and heading, from rest on its start; training.env.paper_shape_path),
every state labelled by the best classical controller, whose feed-forward of the target's velocity
the planner's flights (a fixed target) never show; each round's network then also flies the
paper's paths at 0.2 and 1.5 m/s on the twin.

``python -m training.oracle_clone`` (about 5 minutes a round on the 2-core host; the shipped
``oracle_clone``: policy/weights/oracle_clone/TRAINING.md).
"""

import argparse
import json
import re
import time

import numpy as np
import torch

from firmware_bridge.pid_agents import best_classical_agent
from flightsim import constants as C
from flightsim.paper import TARGET_NED
from flightsim.twin import Twin
from training import evaluate as E
from training.env import paper_shape_path, sample_envelope_start, sample_paper_start
from training.oracle_mpc import add_planner_arguments, flight_as_plan, improve_plan
from training.perturbations import Perturbations
from training.protocols import TRAJECTORY_ABORT_DISTANCE_M, robustness_start_states
from training.sac import Actor
from training.twin_env import TwinGoToTargetVectorEnv


class Clone:
    """The network as an evaluation agent: its mean action, on the ``history`` observation."""

    name, observation = "oracle clone", "history"

    def __init__(self, actor: Actor):
        self.actor = actor

    def reset(self, index: int, env) -> None:
        pass

    def act(self, obs, envs=None, slots=None) -> np.ndarray:
        with torch.no_grad():
            return torch.tanh(self.actor(torch.as_tensor(obs, dtype=torch.float32))[0]).numpy()


class CloneThenTeacher(Clone):
    """The network for an episode's first ``switch`` steps, then the best classical controller
    (as the oracle flies): what the network's approach is worth alone."""

    name = "oracle clone, then the best classical controller"

    def __init__(self, actor: Actor, switch: int, n: int):
        super().__init__(actor)
        self.switch, self.teacher, self.t = switch, best_classical_agent(), np.zeros(n, dtype=int)

    def act(self, obs, envs=None, slots=None) -> np.ndarray:
        slots = np.arange(len(obs)) if slots is None else np.asarray(slots)
        out = super().act(obs)
        late = self.t[slots] >= self.switch
        if late.any():
            out[late] = self.teacher.act(obs[late], None)
        self.t[slots] += 1
        return out


TRAINED_BY = re.compile(r"DAgger on the oracle's sampling planner \(training\.oracle_clone: (.*), \d+ labels\), "
                        r"no SAC step")
"""A saved round's ``trained_by``: group 1 says which rounds trained it."""


def trained_by(a: argparse.Namespace, rounds: int, labels: int, before: str | None = None) -> str:
    """What trained a saved round, in the shipped ``oracle_clone``'s words; a ``--resume``d run
    names the rounds of the file it went on from (``before``: what that file's own ``trained_by``
    says of them, or else its name's round + 1) before its own."""
    start = f" from {a.init!r}" if a.init else ""
    extra = [f"{n} {what}" for n, what in ((a.yaw_steps, "yaw steps"), (a.path_flights, "moving-target flights")) if n]
    by_classical = f" with {' and '.join(extra)} a round labelled by the best classical controller" if extra else ""
    if a.resume:
        before = before or f"{int(a.resume.rsplit('.round', 1)[1]) + 1} rounds{start}"
        done = f"{before}, then {rounds}{by_classical}"
    else:
        done = f"{rounds} rounds{start}{by_classical}"
    return f"DAgger on the oracle's sampling planner (training.oracle_clone: {done}, {labels} labels), no SAC step"


def resumed_rounds(resume: str) -> str | None:
    """What the ``--resume``d round's own file says trained it (:data:`TRAINED_BY`'s group), if it
    says so: the rounds before it, for :func:`trained_by`."""
    from policy.actor import load_actor

    try:
        said = load_actor(f"{resume}.npz").trained_by
    except (OSError, ValueError):
        return None
    m = TRAINED_BY.fullmatch(said or "")
    return m.group(1) if m else None


def export(actor: Actor, path: str, a: argparse.Namespace, rounds: int, labels: int,
           before: str | None = None) -> None:
    """The network as policy.actor flies it (``uav eval`` / training.ablation take the path), saying
    what trained it (policy.actor.trained_by) as the shipped ``oracle_clone`` does."""
    from policy.actor import actor_from_state_dict
    from policy.observation import OBSERVATION_VERSIONS

    meta = {"observation_layout": "history", "observation_version": OBSERVATION_VERSIONS["history"],
            "trained_by": trained_by(a, rounds, labels, before), "args": vars(a)}
    actor_from_state_dict(actor.state_dict(), meta).save(path)


def init_from(actor: Actor, name: str) -> None:
    """Copy a shipped policy's layers (policy.actor.load_actor) into ``actor``'s net and mean."""
    from policy.actor import load_actor

    layers = load_actor(name).layers
    linears = [m for m in actor.net if isinstance(m, torch.nn.Linear)] + [actor.mean]
    if [tuple(m.weight.shape[::-1]) for m in linears] != [w.shape for w, _ in layers]:
        raise ValueError(f"{name}'s layers {[w.shape for w, _ in layers]} do not fit --hidden {list(actor.net)}")
    with torch.no_grad():
        for m, (w, b) in zip(linears, layers, strict=True):
            m.weight.copy_(torch.as_tensor(w.T))
            m.bias.copy_(torch.as_tensor(b))


def fly_and_label(starts, learner: Clone | None, a: argparse.Namespace, rng: np.random.Generator,
                  delay: int = 0, after: Clone | None = None):
    """Fly ``starts`` for ``a.steps`` control steps (the oracle where ``learner`` is None), every
    command ``delay`` control steps late (the planner knows it and the commands in flight):
    (observations, labels) of every state flown before an episode ended.  With a delay the
    labels after the switch, and the plan the planner starts from, are ``after``'s (the frozen
    start network, which flies the delay) where given: the best classical controller does not
    survive two steps of it."""
    n, H, T = len(starts), a.horizon, a.steps
    episodes = [{**E.PAPER_EPISODE, "perturbations": Perturbations(action_delay_steps=delay)}] * n
    teacher = best_classical_agent() if delay == 0 or after is None else after
    plan_of_flight, _ = flight_as_plan(teacher, starts, episodes, T, H)
    targets = np.broadcast_to(np.asarray(TARGET_NED), (n, T + H + 2, 3))
    abort = np.full(n, E.PAPER_EPISODE["termination_distance_m"])
    env = TwinGoToTargetVectorEnv(n, observation="history")
    obs, _ = env.reset(seed=0, options={"start_states": starts, "vehicles": [dict(e) for e in episodes]})
    rollouts = Twin(n * a.samples)
    plan = plan_of_flight[:, :H].copy()
    live = np.ones(n, dtype=bool)
    seen, labels = [], []
    in_flight = [np.zeros((n, C.ACTION_SIZE))] * delay  # the link starts at zero
    for step in range(T):
        if step < a.switch:
            plan = improve_plan(plan, env.twin, rollouts, in_flight, step, targets, abort, a, rng)
            label = plan[:, 0].astype(np.float32)
        else:
            label = teacher.act(obs, None)
        seen.append(obs[live].copy())
        labels.append(label[live])
        action = label if learner is None else learner.act(obs)
        if in_flight:
            in_flight = in_flight[1:] + [np.asarray(action, dtype=np.float64)]
        plan = np.concatenate([plan[:, 1:], plan_of_flight[:, min(step + H + 1, T + H - 1)][:, None]], 1)
        obs, _, term, trunc, _ = env.step(action)
        live &= ~(term | trunc)
    return np.concatenate(seen), np.concatenate(labels)


def fly_labelled_by_the_best_classical(starts, episodes: list[dict], learner: Clone | None, steps: int):
    """Fly ``episodes`` from ``starts`` for ``steps`` control steps on the twin, by ``learner`` (the
    best classical controller where None): the (observations, labels) of every state flown before
    an episode ended, each labelled by the best classical controller."""
    teacher = best_classical_agent()
    env = TwinGoToTargetVectorEnv(len(starts), observation="history")
    obs, _ = env.reset(seed=0, options={"start_states": starts, "vehicles": episodes})
    live = np.ones(len(starts), dtype=bool)
    seen, labels = [], []
    for _ in range(steps):
        label = teacher.act(obs, None)
        seen.append(obs[live].copy())
        labels.append(label[live])
        obs, _, term, trunc, _ = env.step(label if learner is None else learner.act(obs))
        live &= ~(term | trunc)
    return np.concatenate(seen), np.concatenate(labels)


def fly_yaw_steps(n: int, learner: Clone | None, steps: int, rng: np.random.Generator):
    """``n`` yaw steps flown ``steps`` control steps by ``learner`` (the best classical controller
    where None), hovering on the target at any heading with a target yaw drawn anywhere: the
    (observations, labels) of every state, labelled by the best classical controller."""
    starts = [sample_envelope_start(rng, TARGET_NED, position_m=0.0, tilt_rad=0.0, speed_mps=0.0, rate_radps=0.0)
              for _ in range(n)]
    episodes = [{**E.PAPER_EPISODE, "target_yaw_rad": float(rng.uniform(-np.pi, np.pi))} for _ in starts]
    return fly_labelled_by_the_best_classical(starts, episodes, learner, steps)


def fly_path_flights(n: int, learner: Clone | None, steps: int, rng: np.random.Generator):
    """``n`` flights of ``steps`` control steps by ``learner`` (the best classical controller where
    None) after a moving target on one of the paper's paths (training.env.paper_shape_path: a
    random speed of 0.2-2 m/s and heading, from a target anywhere in the general task's fence), each
    from rest, level, on the path's start at any heading: the (observations, labels) of every state,
    labelled by the best classical controller (its feed-forward of the target's velocity)."""
    starts, episodes = [], []
    for _ in range(n):
        target = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), -rng.uniform(1.5, 3.5)])
        pos, vel = paper_shape_path(rng, target, steps)
        starts.append(sample_envelope_start(rng, pos[0], position_m=0.0, tilt_rad=0.0, speed_mps=0.0,
                                            rate_radps=0.0))
        episodes.append({"target_path_ned": pos, "target_velocity_ned": vel, "max_steps": steps,
                         "termination_distance_m": TRAJECTORY_ABORT_DISTANCE_M})
    return fly_labelled_by_the_best_classical(starts, episodes, learner, steps)


def paths_summary(agent) -> dict[str, float]:
    """The paper's paths at 0.2 and 1.5 m/s on the twin: mean distance [m] by path and speed."""
    rows, _ = E.trajectories(agent, simulator="twin")
    return {f"{r['path']} {r['speed_mps']}": round(r["mean_distance_m"], 4) for r in rows}


def fly_anchor(vec, learner: Clone, anchor: Clone, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The learner flies ``vec`` (the start's own training environments) ``steps`` steps, each
    state labelled by the network it started from (frozen): what keeps it what it was away from
    the oracle's states."""
    obs = vec.reset()
    seen, labels = [], []
    for _ in range(steps):
        seen.append(obs.copy())
        labels.append(anchor.act(obs))
        obs, *_ = vec.step(learner.act(obs))
    return np.concatenate(seen), np.concatenate(labels)


def fit(actor: Actor, obs: np.ndarray, labels: np.ndarray, a: argparse.Namespace, gen: torch.Generator) -> float:
    """Adam on the mean squared distance of tanh(mean) to the labels; the last 200 batches' loss."""
    o, y = torch.as_tensor(obs), torch.as_tensor(labels)
    opt = torch.optim.Adam([*actor.net.parameters(), *actor.mean.parameters()], lr=a.lr)
    losses = []
    for update in range(a.updates):
        for group in opt.param_groups:
            group["lr"] = a.lr * 0.5 * (1 + np.cos(np.pi * update / a.updates))
        i = torch.randint(len(o), (a.batch,), generator=gen)
        loss = ((torch.tanh(actor(o[i])[0]) - y[i]) ** 2).sum(1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return float(np.mean(losses[-200:]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--starts", type=int, default=256, help="random training starts a round")
    p.add_argument("--steps", type=int, default=120, help="control steps flown and labelled a start")
    p.add_argument("--switch", type=int, default=40, help="control steps the oracle labels, then the teacher")
    add_planner_arguments(p)
    p.add_argument("--test-starts", type=int, default=216, help="fly the first this many of the 216 after each round")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--updates", type=int, default=6000, help="Adam steps a round (from the last round's network)")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init", default=None, help="start from this shipped policy's network (its sizes)")
    p.add_argument("--anchor-config", default=None, metavar="C.json",
                   help="each round also fly this training config's environments (uav train --config), the states "
                        "labelled by the --init network: it stays itself away from the oracle's states")
    p.add_argument("--delays", type=int, nargs="+", default=[0],
                   help="the round's starts shared out over these action delays (control steps), each planned "
                        "with it; a delayed flight's labels after the switch are the --init network's")
    p.add_argument("--yaw-steps", type=int, default=0,
                   help="yaw steps at hover flown a round, labelled by the best classical controller")
    p.add_argument("--path-flights", type=int, default=0,
                   help="moving-target flights (the paper's paths, 0.2-2 m/s) a round, labelled by the best "
                        "classical controller")
    p.add_argument("--path-steps", type=int, default=240, help="control steps a moving-target flight")
    p.add_argument("--anchor-envs", type=int, default=256)
    p.add_argument("--anchor-steps", type=int, default=250)
    p.add_argument("--resume", default=None, metavar="SAVE.roundK",
                   help="go on from this --save run's network and labels, flying the network from round 0")
    p.add_argument("--save", default=None, help="write each round's network to SAVE.roundK.pt (its state_dict) "
                                                "and SAVE.roundK.npz (policy.actor's file)")
    a = p.parse_args()
    rng = np.random.default_rng(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    torch.manual_seed(a.seed)
    actor = Actor(tuple(a.hidden), obs_size=46)
    anchor_vec = anchor = None
    if a.init:
        init_from(actor, a.init)
        anchor = Clone(Actor(tuple(a.hidden), obs_size=46))
        anchor.actor.load_state_dict(actor.state_dict())
    if any(a.delays) and not a.init:
        raise SystemExit("--delays needs --init (the network that labels a delayed flight after the switch)")
    if a.anchor_config:
        from training.sac_config import SACConfig
        from training.trainer import make_training_envs

        if not a.init:
            raise SystemExit("--anchor-config needs --init (the network whose own actions anchor it)")
        with open(a.anchor_config) as f:
            cfg = SACConfig.from_dict(json.load(f), {"num_envs": a.anchor_envs})
        anchor_vec = make_training_envs(cfg, a.seed)
    data_obs, data_labels = [], []
    before = resumed_rounds(a.resume) if a.resume else None
    if a.resume:
        actor.load_state_dict(torch.load(f"{a.resume}.pt"))
        with np.load(f"{a.resume.rsplit('.round', 1)[0]}.data.npz") as d:
            data_obs, data_labels = [d["obs"]], [d["labels"]]
    test = [E.EpisodeSpec(s, dict(E.PAPER_EPISODE)) for s in robustness_start_states()[:a.test_starts]]
    teacher = E.episodes_summary(E.run_episodes_on_twin(best_classical_agent(), test))
    paths = {"best_classical_paths": paths_summary(best_classical_agent())} if a.path_flights else {}
    print(json.dumps({"args": vars(a), "best_classical": teacher, **paths}), flush=True)
    for round_ in range(a.rounds):
        t0 = time.perf_counter()
        starts = [sample_paper_start(rng) for _ in range(a.starts)]
        for k, delay in enumerate(a.delays):
            o, y = fly_and_label(starts[k::len(a.delays)], None if round_ == 0 and not a.resume else Clone(actor),
                                 a, rng, delay, anchor)
            data_obs.append(o)
            data_labels.append(y)
        if a.yaw_steps:
            o, y = fly_yaw_steps(a.yaw_steps, None if round_ == 0 and not a.resume else Clone(actor), a.steps, rng)
            data_obs.append(o)
            data_labels.append(y)
        if a.path_flights:
            o, y = fly_path_flights(a.path_flights, None if round_ == 0 and not a.resume else Clone(actor),
                                    a.path_steps, rng)
            data_obs.append(o)
            data_labels.append(y)
        if anchor_vec is not None:
            o, y = fly_anchor(anchor_vec, Clone(actor), anchor, a.anchor_steps)
            data_obs.append(o)
            data_labels.append(y)
        t_label = time.perf_counter() - t0
        data_obs, data_labels = [np.concatenate(data_obs)], [np.concatenate(data_labels)]  # every label so far
        loss = fit(actor, data_obs[0], data_labels[0], a, gen)
        res = E.run_episodes_on_twin(Clone(actor), test)
        handed = E.run_episodes_on_twin(CloneThenTeacher(actor, a.switch, len(test)), test)
        delayed = {f"clone_delay_{d}": E.episodes_summary(E.run_episodes_on_twin(Clone(actor), [
            E.EpisodeSpec(t.start, {**t.options, "perturbations": Perturbations(action_delay_steps=d)}) for t in test]))
            for d in a.delays if d}
        if a.path_flights:
            delayed["clone_paths"] = paths_summary(Clone(actor))
        if a.save:
            torch.save(actor.state_dict(), f"{a.save}.round{round_}.pt")
            export(actor, f"{a.save}.round{round_}.npz", a, round_ + 1, len(data_obs[0]), before)
            np.savez(f"{a.save}.data.npz", obs=data_obs[0], labels=data_labels[0])
        print(json.dumps({"round": round_, "labels": len(data_obs[0]), "label_s": round(t_label, 1),
                          "fit_s": round(time.perf_counter() - t0 - t_label, 1), "loss": round(loss, 5),
                          "clone": E.episodes_summary(res),
                          "clone_then_teacher": E.episodes_summary(handed), **delayed}), flush=True)


if __name__ == "__main__":
    main()
