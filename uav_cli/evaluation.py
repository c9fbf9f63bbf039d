"""``uav eval``: the paper's protocols and ours, a policy beside the PID and the paper's policy;
``uav eval all`` (every protocol of issue #11, many policies, one JSON) and ``uav eval bars``
(issue #11's bars from those files)."""

from __future__ import annotations

import json
import time
from enum import Enum
from pathlib import Path

import typer

from uav_cli.common import SHIPPED_NAMES, usage_error, write_json

app = typer.Typer(help="Evaluate policies and the PID: the paper's protocols and ours.", no_args_is_help=True)


class Protocol(str, Enum):
    robustness = "robustness"
    trajectories = "trajectories"
    recovery = "recovery"
    envelope = "envelope"
    model_error = "model-error"


COMPARED = ("best-classical", "pid")
"""The classical controllers flown beside a policy: the best one this project has (the observation
PID with its feed-forward and the general recipe's teacher gains) and the firmware's cascaded PID
(--controller also takes the others of firmware_bridge.pid_agents.CLASSICAL_CONTROLLERS: the best
one behind the predictor for a known action delay, predictor-N)."""


def _agent(name: str):
    """training.evaluate.agent_for, a bad name a usage error."""
    from training import evaluate as E

    try:
        return E.agent_for(name)
    except (FileNotFoundError, ValueError) as exc:
        usage_error(str(exc))


def _protocol_command(protocol: Protocol):
    def command(
        policy: str = typer.Option(None, "--policy", help=f"a shipped policy ({SHIPPED_NAMES}) "
                                                           "or a checkpoint/weights path"),
        controller: str = typer.Option(None, "--controller", help="a classical controller alone: best-classical "
                                                                   "(the best we have), pid (the firmware's) or "
                                                                   "predictor-N (the best behind a predictor for "
                                                                   "N steps of action delay)"),
        json_path: Path = typer.Option(None, "--json", help="write the results as JSON here"),
        plots: Path = typer.Option(Path("eval_plots"), "--plots", help="folder for the PNG figures"),
        compare: bool = typer.Option(True, help="also run the best classical controller and the firmware PID "
                                                "(and, beside another policy, the paper's policy) beside a policy"),
        episodes: int = typer.Option(1000, help="envelope: seeded random starts"),
        simulator: str = typer.Option("jsbsim", help="where the episodes fly: jsbsim (the reference) or twin "
                                                     "(the vectorised twin: figures within rounding, no plots)"),
    ) -> None:
        run_protocol(protocol, policy, controller, json_path, plots, compare, episodes, simulator)

    command.__doc__ = f"Run the {protocol.value} protocol; ours beside the PID and the paper's numbers (or policy)."
    return command


for _p in Protocol:
    app.command(_p.value)(_protocol_command(_p))


def _on_twin(protocol: Protocol, agent, episodes: int):
    """A protocol's summary flown on the twin (no traces, so no plots)."""
    from training import evaluate as E

    if protocol is Protocol.robustness:
        return E.robustness(agent, simulator="twin")[0]
    if protocol is Protocol.trajectories:
        return E.trajectories(agent, simulator="twin")[0]
    if protocol is Protocol.recovery:
        return E.recovery(agent, simulator="twin")[0]
    if protocol is Protocol.envelope:
        return E.envelope(agent, n=episodes, simulator="twin")[0]
    return E.model_error(agent, simulator="twin")


def run_protocol(protocol: Protocol, policy: str | None, controller: str | None, json_path: Path | None,
                 plots: Path, compare: bool, episodes: int, simulator: str = "jsbsim") -> None:
    """Run a protocol: the paper's three, or envelope / model-error; ours beside the PID and the
    paper's numbers (or the paper's policy); write JSON and PNGs (JSBSim only: a plot reads the
    episode's trace)."""
    from training import SIMULATORS
    from training import evaluate as E
    from training import report as R

    if simulator not in SIMULATORS:
        usage_error(f"unknown simulator {simulator!r}; valid: {', '.join(SIMULATORS)}")
    on_jsbsim = simulator == "jsbsim"

    from firmware_bridge.pid_agents import CLASSICAL_CONTROLLERS

    agents = {}
    if policy is None and controller is None:
        usage_error(f"give --policy default|PATH or --controller {'|'.join(CLASSICAL_CONTROLLERS)}")
    if controller is not None:
        if controller not in CLASSICAL_CONTROLLERS:
            usage_error(f"unknown controller {controller!r}; valid: {', '.join(CLASSICAL_CONTROLLERS)}")
        agents[controller] = _agent(controller)
    if policy is not None:
        agents = {"sac": _agent(policy), **agents}
        for name in COMPARED if compare else ():
            agents.setdefault(name, _agent(name))
        if compare and protocol in (Protocol.envelope, Protocol.model_error) and policy != "paper":
            agents["paper policy"] = _agent("paper")
    primary = next(iter(agents))
    results = {}
    for name, agent in agents.items():
        if not on_jsbsim:
            summary = _on_twin(protocol, agent, episodes)
        elif protocol is Protocol.robustness:
            summary, res = E.robustness(agent, record=True)
            R.plot_robustness(res, f"{name}: 216 robustness starts", plots / f"robustness_{name}.png")
            worst = max(range(len(res)), key=lambda i: res[i].mean_distance_m)
            R.plot_episode(res[0].trace, f"{name}: robustness start 0", plots / f"robustness_{name}_ep0.png")
            R.plot_episode(res[worst].trace, f"{name}: worst start {worst}", plots / f"robustness_{name}_worst.png")
        elif protocol is Protocol.trajectories:
            summary, res = E.trajectories(agent, record=True)
            for t, r in zip(summary, res, strict=True):
                R.plot_episode(r.trace, f"{name}: {t['path']} at {t['speed_mps']} m/s",
                               plots / f"trajectory_{name}_{t['path']}_{t['speed_mps']}.png")
        elif protocol is Protocol.recovery:
            summary, res = E.recovery(agent, record=True)
            R.plot_episode(res[0].trace, f"{name}: recovery", plots / f"recovery_{name}.png")
        elif protocol is Protocol.envelope:
            summary, _ = E.envelope(agent, n=episodes)
        else:
            summary = E.model_error(agent)
        results[name] = summary
    if protocol is Protocol.envelope and on_jsbsim:
        R.plot_envelope(results, plots / "envelope.png")
    elif protocol is Protocol.model_error and on_jsbsim:
        R.plot_model_error(results, plots / "model_error.png")
    table = {Protocol.robustness: R.robustness_table, Protocol.trajectories: R.trajectories_table,
             Protocol.recovery: R.recovery_table, Protocol.envelope: R.envelope_table,
             Protocol.model_error: R.model_error_table}[protocol](results)
    typer.echo(table)
    if on_jsbsim:
        typer.echo(f"figures: {plots}/")
    if json_path is not None:
        payload = {protocol.value: results[primary], "agent": primary, "simulator": simulator,
                   "others": {k: v for k, v in results.items() if k != primary}}
        write_json(json_path, payload)


@app.command("all")
def all_cmd(
    out: Path = typer.Argument(..., help="the JSON file to write: one entry per policy, every protocol's summary"),
    policies: list[str] = typer.Argument(None, help="shipped names, weights/checkpoint paths, 'best-classical' "
                                                    "(the best classical controller) or 'pid' (the firmware's "
                                                    "cascaded PID) [default: default best-classical pid]"),
    only: list[str] = typer.Option(None, "--only", help="run only this protocol (repeatable): robustness, "
                                                        "envelope, model-error, trajectories, yaw-step, recovery"),
    episodes: int = typer.Option(1000, help="envelope: seeded random starts"),
) -> None:
    """Every protocol of issue #11 for the named policies, in one JSON file (`uav eval bars` reads it).

    Minutes a policy, more for the PID; two processes (e.g. one for the policies, one for the PID)
    use both cores. Each protocol alone: `uav eval robustness|trajectories|...`."""
    from training.report import PROTOCOLS

    protocols = tuple(p.replace("-", "_") for p in only) if only else PROTOCOLS
    unknown = [p for p in protocols if p not in PROTOCOLS]
    if unknown:
        usage_error(f"unknown protocol {unknown[0]!r}; valid: " + ", ".join(p.replace("_", "-") for p in PROTOCOLS))
    if episodes < 1:
        usage_error(f"--episodes must be >= 1, got {episodes}")
    names = list(dict.fromkeys(policies or ["default", "best-classical", "pid"]))
    agents = {name: _agent(name) for name in names}  # every name checked before anything flies
    from training.evaluate import every_protocol

    results, t0 = {}, time.time()
    for name, agent in agents.items():
        results[name] = every_protocol(agent, protocols, envelope_episodes=episodes)
        typer.echo(f"{name}: done at {time.time() - t0:.0f} s", err=True)
        write_json(out, results)  # after each policy: a long run keeps what it has measured


@app.command("bars")
def bars_cmd(
    files: list[str] = typer.Argument(..., help="`uav eval all` JSON files (their entries merged, later files win)"),
) -> None:
    """Issue #11's bars, one Markdown row per policy of `uav eval all`'s JSON files.

    The 1.5 m/s bar's PID reference is the files' "pid" entry (the PID measured in the same run),
    else the one measured beside the shipped general policy (policy/weights/general/eval.json)."""
    from training.report import bars_table, missing_protocols

    policies: dict[str, dict] = {}
    for f in files:
        try:
            data = json.loads(Path(f).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            usage_error(f"{f}: {exc}")
        if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
            usage_error(f"{f}: not `uav eval all` output (a JSON object of policy -> protocol results)")
        policies.update(data)
    missing = missing_protocols(policies)
    if missing:
        usage_error("the bars need every protocol (`uav eval all` without --only); missing " + ", ".join(missing))
    try:
        table = bars_table(policies)
    except (KeyError, TypeError) as exc:
        usage_error(f"not `uav eval all` output: no {exc} in an entry")
    typer.echo(table)
