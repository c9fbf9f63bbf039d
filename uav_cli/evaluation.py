"""``uav eval``: the paper's protocols and ours, a policy beside the PID and the paper's policy."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer

from uav_cli.common import usage_error, write_json

app = typer.Typer()


class Protocol(str, Enum):
    robustness = "robustness"
    trajectories = "trajectories"
    recovery = "recovery"
    envelope = "envelope"
    model_error = "model-error"


@app.command("eval")
def eval_cmd(
    protocol: Protocol = typer.Argument(..., help="which of the paper's protocols"),
    policy: str = typer.Option(None, "--policy",
                               help="a shipped policy (default = general, paper, wide) or a checkpoint/weights path"),
    controller: str = typer.Option(None, "--controller", help="'pid' for the classical baseline"),
    json_path: Path = typer.Option(None, "--json", help="write the results as JSON here"),
    plots: Path = typer.Option(Path("eval_plots"), "--plots", help="folder for the PNG figures"),
    compare: bool = typer.Option(True, help="also run the PID baseline (and, beside another policy, the paper's "
                                            "policy) beside a policy"),
    episodes: int = typer.Option(1000, help="envelope: seeded random starts"),
) -> None:
    """Run a protocol: the paper's three, or envelope / model-error; ours beside the PID and the
    paper's numbers (or the paper's policy); write JSON and PNGs."""
    from training import evaluate as E
    from training import report as R

    agents = {}
    if policy is None and controller is None:
        usage_error("give --policy default|PATH or --controller pid")
    if controller is not None:
        if controller != "pid":
            usage_error(f"unknown controller {controller!r}; valid: pid")
        agents["pid"] = E.PidAgent()
    if policy is not None:
        from policy.actor import load_actor

        try:
            actor = load_actor(policy)
        except (FileNotFoundError, ValueError) as exc:
            usage_error(str(exc))
        agents = {"sac": E.PolicyAgent(actor), **agents}
        if compare and "pid" not in agents:
            agents["pid"] = E.PidAgent()
        if compare and protocol in (Protocol.envelope, Protocol.model_error) and policy != "paper":
            agents["paper policy"] = E.PolicyAgent(load_actor("paper"))
    primary = next(iter(agents))
    results = {}
    for name, agent in agents.items():
        if protocol is Protocol.robustness:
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
    if protocol is Protocol.envelope:
        R.plot_envelope(results, plots / "envelope.png")
    elif protocol is Protocol.model_error:
        R.plot_model_error(results, plots / "model_error.png")
    table = {Protocol.robustness: R.robustness_table, Protocol.trajectories: R.trajectories_table,
             Protocol.recovery: R.recovery_table, Protocol.envelope: R.envelope_table,
             Protocol.model_error: R.model_error_table}[protocol](results)
    typer.echo(table)
    typer.echo(f"figures: {plots}/")
    if json_path is not None:
        payload = {protocol.value: results[primary], "agent": primary,
                   "others": {k: v for k, v in results.items() if k != primary}}
        write_json(json_path, payload)
