"""Sweeps and seed studies on Ray Tune: each trial is the ordinary training loop
(:func:`training.trainer.train`, the code of ``uav train``), reporting every periodic evaluation.

A sweep is a YAML file::

    name: seeds                   # the folder under --out, and the Tune experiment's name
    recipe: fast                  # the base recipe (training.sac_config.RECIPES)
    config: {total_env_steps: 400000, torch_threads: 1}   # fixed SACConfig overrides
    search:                       # SACConfig field -> a distribution (the imitation section's dotted)
      seed: {grid: [1, 2, 3]}
      imitation.rounds: {grid: [8, 12]}
      actor_lr: {loguniform: [1.0e-4, 1.0e-3]}
      batch_size: {choice: [128, 256]}
    searcher: grid                # grid | random | optuna (Tune's searchers)
    num_samples: 1                # samples per grid point (random/optuna: the number of trials)
    metric: mean_distance_m       # what "best" means: any reported figure ...
    mode: min                     # ... minimised or maximised
    asha: {grace_period: 100000, reduction_factor: 2}   # optional early stopping on env steps
    max_concurrent: 2             # trials at once (default: cores // torch_threads)

Locally it starts a Ray instance sized to this machine; ``address`` runs the same sweep on an
existing cluster.  Results, checkpoints and the table go to one storage folder.
"""

from __future__ import annotations

import csv
import json
import math
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

SEARCHERS = ("grid", "random", "optuna")
DISTRIBUTIONS = ("grid", "choice", "uniform", "loguniform", "randint")
REPORTED = ("env_steps", "wallclock_s", "survived", "episodes", "mean_distance_m", "median_final_distance_m",
            "best", "bar_met")
"""What every trial reports at each periodic evaluation (plus perturbed_* with 'general' validation)."""
SPEC_KEYS = ("name", "recipe", "config", "search", "searcher", "num_samples", "metric", "mode", "asha",
             "max_concurrent")


class SweepError(ValueError):
    """A sweep that cannot start: the message is one line that says what to fix (a wrong spec)."""


class SweepUnavailable(SweepError):
    """What the sweep needs is not there: Ray not installed, no cluster at the address."""


@dataclass
class SweepSpec:
    name: str
    """The experiment's name: its folder under the storage path."""
    recipe: str = "fast"
    """The base recipe every trial starts from."""
    config: dict[str, Any] = field(default_factory=dict)
    """Fixed SACConfig overrides for every trial."""
    search: dict[str, dict] = field(default_factory=dict)
    """SACConfig field -> {distribution: arguments}."""
    searcher: str = "grid"
    """grid (every grid point), random (num_samples draws), optuna (Tune's OptunaSearch)."""
    num_samples: int = 1
    """Tune's num_samples: repeats of the grid, or the number of random/optuna trials."""
    metric: str = "mean_distance_m"
    """The reported figure that ranks the trials (and that ASHA and Optuna optimise)."""
    mode: str = "min"
    """'min' or 'max' for the metric."""
    asha: dict[str, float] | None = None
    """ASHA early stopping on env steps: grace_period, reduction_factor (max_t = total_env_steps)."""
    max_concurrent: int | None = None
    """Trials at once; default cores // torch_threads, so trials x threads <= cores."""

    @classmethod
    def load(cls, path: Path) -> SweepSpec:
        import yaml

        try:
            raw = yaml.safe_load(Path(path).read_text())
        except FileNotFoundError:
            raise SweepError(f"sweep file not found: {path}") from None
        except yaml.YAMLError as exc:
            raise SweepError(f"{path} is not valid YAML: {str(exc).splitlines()[0]}") from None
        if not isinstance(raw, dict):
            raise SweepError(f"{path} must be a mapping of {', '.join(SPEC_KEYS)}")
        unknown = set(raw) - set(SPEC_KEYS)
        if unknown:
            raise SweepError(f"unknown sweep key(s) {sorted(unknown)}; valid: {list(SPEC_KEYS)}")
        if "name" not in raw:
            raise SweepError(f"{path}: a sweep needs a name")
        spec = cls(**raw)
        spec.validate()
        return spec

    def validate(self) -> None:
        """Every field known, every range well formed, the searcher real: before anything starts."""
        from training.sac_config import RECIPES, SACConfig, config_names

        if self.recipe not in RECIPES:
            raise SweepError(f"unknown recipe {self.recipe!r}; valid: {sorted(RECIPES)}")
        if self.searcher not in SEARCHERS:
            raise SweepError(f"unknown searcher {self.searcher!r}; valid: {list(SEARCHERS)}")
        if self.mode not in ("min", "max"):
            raise SweepError(f"mode must be min or max, got {self.mode!r}")
        if self.metric not in REPORTED and not self.metric.startswith("perturbed_"):
            raise SweepError(f"unknown metric {self.metric!r}; reported: {list(REPORTED)} (+ perturbed_*)")
        names = config_names()
        for name in [*self.config, *self.search]:
            if name not in names:
                raise SweepError(f"unknown config field {name!r} (training.sac_config.SACConfig)")
        for name, dist in self.search.items():
            if not isinstance(dist, dict) or len(dist) != 1 or next(iter(dist)) not in DISTRIBUTIONS:
                raise SweepError(f"search.{name} must be one of {{{', '.join(DISTRIBUTIONS)}: ...}}, got {dist!r}")
            kind, args = next(iter(dist.items()))
            if kind in ("grid", "choice"):
                if not isinstance(args, list) or not args:
                    raise SweepError(f"search.{name}.{kind} must be a non-empty list, got {args!r}")
            else:
                ok = (isinstance(args, list) and len(args) == 2 and all(isinstance(v, (int, float)) for v in args)
                      and all(math.isfinite(v) for v in args) and args[0] < args[1])
                if not ok or (kind == "loguniform" and args[0] <= 0):
                    raise SweepError(f"search.{name}.{kind} must be [low, high] with low < high"
                                     f"{' and low > 0' if kind == 'loguniform' else ''}, got {args!r}")
            if self.searcher == "optuna" and kind == "grid":
                raise SweepError(f"search.{name}: optuna samples; use choice instead of grid")
        if not isinstance(self.num_samples, int) or self.num_samples < 1:
            raise SweepError(f"num_samples must be an integer >= 1, got {self.num_samples!r}")
        if self.asha is not None:
            unknown = set(self.asha) - {"grace_period", "reduction_factor"}
            if unknown:
                raise SweepError(f"unknown asha key(s) {sorted(unknown)}; valid: grace_period, reduction_factor")
        # every trial's config must be a valid SACConfig: check the base and each grid/choice value
        base = {"recipe": self.recipe, **self.config}
        try:
            SACConfig.from_dict(base).validate()
            for name, dist in self.search.items():
                kind, args = next(iter(dist.items()))
                for v in (args if kind in ("grid", "choice") else args[:1]):
                    SACConfig.from_dict(base, {name: v}).validate()
        except ValueError as exc:
            raise SweepError(f"bad trial config: {exc}") from None

    def base_config(self) -> dict:
        return {"recipe": self.recipe, **self.config}

    def torch_threads(self) -> int:
        from training.sac_config import RECIPES

        return int(self.config.get("torch_threads", RECIPES[self.recipe].torch_threads))

    def param_space(self) -> dict:
        from ray import tune

        space = {}
        for name, dist in self.search.items():
            kind, args = next(iter(dist.items()))
            space[name] = {"grid": tune.grid_search, "choice": tune.choice}[kind](list(args)) \
                if kind in ("grid", "choice") else getattr(tune, kind)(*args)
        return space


def _trial(config: dict, base: dict) -> None:
    """One trial: the ordinary training loop, each periodic evaluation reported to Tune."""
    from ray import tune

    from training.sac_config import SACConfig
    from training.trainer import train

    cfg = SACConfig.from_dict(base, config)
    run_dir = Path(tune.get_context().get_trial_dir()) / "run"
    train(cfg, run_dir, progress=False, log_fn=lambda _msg: None, on_eval=lambda m: tune.report(m))


def check_address(address: str | None) -> None:
    """An address that answers, or a one-line SweepError now (not a minute-long Ray timeout)."""
    if address in (None, "auto"):
        return
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise SweepError(f"--address must be auto, HOST:PORT or ray://HOST:PORT, got {address!r}")
    try:
        with socket.create_connection((host, int(port)), timeout=3.0):
            pass
    except OSError as exc:
        raise SweepUnavailable(f"no Ray cluster answers at {address}: {exc.strerror or exc}") from None


def start_ray(address: str | None) -> None:
    """Connect to the cluster at ``address``, or start a local Ray sized to this machine."""
    import ray

    env = {"env_vars": {"OMP_WAIT_POLICY": "PASSIVE", "PYTHONWARNINGS": "ignore"}}
    if address is None:
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, runtime_env=env, log_to_driver=False,
                 configure_logging=False)
    else:
        try:
            ray.init(address=address, runtime_env=env, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError) as exc:
            raise SweepUnavailable(f"cannot join the Ray cluster at {address}: {str(exc).splitlines()[0]}") from None


def _tuner(spec: SweepSpec, storage: Path, restore: bool):
    from ray import tune

    threads = spec.torch_threads()
    trainable = tune.with_resources(tune.with_parameters(_trial, base=spec.base_config()), {"cpu": threads})
    if restore:
        return tune.Tuner.restore(str(storage / spec.name), trainable, resume_unfinished=True, restart_errored=True)
    search_alg = None
    if spec.searcher == "optuna":
        from ray.tune.search.optuna import OptunaSearch

        search_alg = OptunaSearch()
    scheduler = None
    if spec.asha is not None:
        from ray.tune.schedulers import ASHAScheduler

        from training.sac_config import SACConfig

        total = SACConfig.from_dict(spec.base_config()).total_env_steps
        scheduler = ASHAScheduler(time_attr="env_steps", max_t=total,
                                  grace_period=int(spec.asha.get("grace_period", total // 4)),
                                  reduction_factor=float(spec.asha.get("reduction_factor", 2)))
    concurrent = spec.max_concurrent or max(1, (os.cpu_count() or 1) // threads)
    return tune.Tuner(
        trainable, param_space=spec.param_space(),
        tune_config=tune.TuneConfig(metric=spec.metric, mode=spec.mode, search_alg=search_alg, scheduler=scheduler,
                                    num_samples=spec.num_samples, max_concurrent_trials=concurrent),
        run_config=tune.RunConfig(name=spec.name, storage_path=str(storage), verbose=1),
    )


def run_sweep(spec_path: Path | None, out: Path, address: str | None = None, resume: Path | None = None) -> dict:
    """Run (or, with ``resume``, finish) a sweep; writes results.csv, results.md, best_recipe.json
    and learning_curves.png into the experiment folder and returns their paths and the table."""
    if resume is not None:
        saved = Path(resume) / "sweep.yaml"
        if not saved.exists():
            raise SweepError(f"--resume: {resume} is not a sweep folder (no sweep.yaml)")
        spec = SweepSpec.load(saved)
        storage = Path(resume).resolve().parent
    else:
        spec = SweepSpec.load(spec_path)
        storage = Path(out).resolve()
    check_address(address)
    try:
        import ray  # noqa: F401
        from ray import tune  # noqa: F401
    except ImportError:
        raise SweepUnavailable('Ray Tune is not installed: pip install -e ".[sweep]"') from None
    exp = storage / spec.name
    if resume is None and (exp / "tuner.pkl").exists():
        raise SweepError(f"{exp} already holds a sweep: --resume {exp} finishes it, or choose another --out")
    start_ray(address)
    try:
        tuner = _tuner(spec, storage, restore=resume is not None)
        exp.mkdir(parents=True, exist_ok=True)
        (exp / "sweep.yaml").write_text(_yaml(spec))
        grid = tuner.fit()
    finally:
        import ray

        ray.shutdown()
    return write_results(spec, grid, exp)


def _yaml(spec: SweepSpec) -> str:
    import yaml

    return yaml.safe_dump({k: getattr(spec, k) for k in SPEC_KEYS if getattr(spec, k) is not None}, sort_keys=False)


def write_results(spec: SweepSpec, grid, exp: Path) -> dict:
    """One row per trial, sorted by the metric's best value; the best trial's config as a recipe."""
    from training.sac_config import SACConfig

    rows = []
    curves = {}
    for result in grid:
        df = result.metrics_dataframe
        if df is None or df.empty or spec.metric not in df:
            rows.append({"trial": Path(result.path).name, **{k: result.config.get(k) for k in spec.search},
                         "status": "no report", "error": str(result.error).splitlines()[0] if result.error else ""})
            continue
        best_value = df[spec.metric].min() if spec.mode == "min" else df[spec.metric].max()
        last = df.iloc[-1]
        rows.append({"trial": Path(result.path).name, **{k: result.config.get(k) for k in spec.search},
                     f"best {spec.metric}": float(best_value), "evaluations": len(df),
                     "env_steps": int(last["env_steps"]), "wallclock_s": float(last["wallclock_s"]),
                     "survived": int(last["survived"]), "mean_distance_m": float(last["mean_distance_m"]),
                     "median_final_distance_m": float(last["median_final_distance_m"]),
                     "bar_env_steps": _first(df, "bar_met", "env_steps"),
                     "bar_wallclock_s": _first(df, "bar_met", "wallclock_s"),
                     "status": "stopped early" if int(last["env_steps"]) < _total(spec, result.config) else "done",
                     "config": {**spec.base_config(), **result.config}})
        # a label matplotlib shows (it hides those starting with "_", as Tune's trial names do)
        label = ", ".join(f"{k}={_format_value(result.config.get(k))}" for k in spec.search) or rows[-1]["trial"]
        curves[label if label not in curves else f"{label} ({rows[-1]['trial'].lstrip('_')})"] = (
            df["env_steps"].tolist(), df[spec.metric].tolist())
    key = f"best {spec.metric}"
    scored = sorted((r for r in rows if key in r), key=lambda r: r[key], reverse=spec.mode == "max")
    rows = scored + [r for r in rows if key not in r]
    columns = ["trial", *spec.search, key, "evaluations", "env_steps", "wallclock_s", "survived",
               "mean_distance_m", "median_final_distance_m", "bar_env_steps", "bar_wallclock_s", "status"]
    with (exp / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    table = _markdown(rows, columns)
    (exp / "results.md").write_text(table + "\n")
    out = {"experiment": str(exp), "trials": len(rows), "table": table, "results_csv": str(exp / "results.csv"),
           "errored": [r["trial"] for r in rows if r.get("status") == "no report"]}
    if scored:
        best = SACConfig.from_dict(scored[0]["config"])
        (exp / "best_recipe.json").write_text(json.dumps(best.to_json(), indent=2) + "\n")
        out["best_recipe"] = str(exp / "best_recipe.json")
        out["best_trial"] = scored[0]["trial"]
    _plot(curves, spec.metric, exp / "learning_curves.png")
    out["learning_curves"] = str(exp / "learning_curves.png")
    return out


def _first(df, flag: str, column: str):
    hit = df[df[flag].astype(bool)]
    return None if hit.empty else float(hit.iloc[0][column])


def _total(spec: SweepSpec, config: dict) -> int:
    from training.sac_config import SACConfig

    return SACConfig.from_dict(spec.base_config(), config).total_env_steps


def _markdown(rows: list[dict], columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_format_value(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _format_value(v) -> str:
    """A value in the results table and the curves' legend: floats to 4 significant digits."""
    if v is None:
        return ""
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _plot(curves: dict, metric: str, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, (x, y) in curves.items():
        ax.plot(x, y, marker="o", ms=3, lw=1, label=name[:60])
    ax.set_xlabel("env steps")
    ax.set_ylabel(metric)
    ax.set_title(f"sweep: {metric} at each periodic evaluation")
    if curves:
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
