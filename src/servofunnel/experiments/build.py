"""From a validated experiment file to a bench, a controller, a run, and its files."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.config.schema import ConfigError, apply_overrides, dump_toml, load_toml, validate
from servofunnel.core.feedback import (
    ConstantFunnel,
    ExponentialFunnel,
    FunnelController,
    FunnelControllerR,
    SampledFunnelController,
    sampled_funnel_design,
)
from servofunnel.core.feedforward import (
    FeedforwardTable,
    LearningError,
    LearningFeedforward,
    ServoConstraintFeedforward,
)
from servofunnel.core.protocols import Controller
from servofunnel.core.reference import ConstantReference, PolynomialTransition, Reference
from servofunnel.core.systems import torsional_oscillator
from servofunnel.core.twodof import TwoDOFController
from servofunnel.errors import UserError
from servofunnel.experiments.schema import EXPERIMENT
from servofunnel.sim.bench.plant import Plant
from servofunnel.sim.bench.presets import TORSIONAL_DEFAULTS, torsional_bench
from servofunnel.sim.files import atomic_writer, is_complete, mark_complete
from servofunnel.sim.results import Result
from servofunnel.sim.simulator import Simulator

__all__ = [
    "Experiment",
    "build_bench",
    "build_controller",
    "build_reference",
    "dump_experiment",
    "experiment_path",
    "experiment_text",
    "list_experiments",
    "load_experiment",
    "output_kind",
    "run_experiment",
    "show_run",
    "simulate_experiment",
]


@dataclass(frozen=True)
class Experiment:
    """A validated experiment: its name, resolved config and source file.

    Attributes
    ----------
    name : str
        The run name (the file's ``name``, else the file stem).
    config : dict
        The resolved config: every field of :data:`~.schema.EXPERIMENT`, defaults filled in.
    source : str
        Where it came from (a path, or ``"<dict>"``).
    """

    name: str
    config: dict[str, Any]
    source: str = ""

    @property
    def rate(self) -> float:
        return float(self.config["rate"])

    @property
    def duration(self) -> float:
        return float(self.config["duration"])


def _data_dir():
    return resources.files("servofunnel.experiments") / "data"


def list_experiments() -> list[tuple[str, str]]:
    """Return ``(name, description)`` of every shipped experiment file, sorted."""
    out = []
    for f in sorted(_data_dir().iterdir(), key=lambda p: p.name):
        if f.name.endswith(".toml"):
            cfg = load_toml(Path(str(f)))
            out.append((f.name[:-5], str(cfg.get("description", ""))))
    return out


def experiment_path(name: str) -> Path:
    """Path of a shipped experiment file.

    Parameters
    ----------
    name : str
        A shipped experiment's name (with or without ``.toml``).

    Raises
    ------
    UserError
        If no such file ships, naming the ones that do.
    """
    stem = name[:-5] if name.endswith(".toml") else name
    f = _data_dir() / f"{stem}.toml"
    if not f.is_file():
        known = ", ".join(n for n, _ in list_experiments())
        raise UserError(f"experiment {name!r}: no such shipped file (known: {known})")
    return Path(str(f))


def experiment_text(name: str) -> str:
    """The text of a shipped experiment file, to copy and edit.

    Parameters
    ----------
    name : str
        A shipped experiment's name (with or without ``.toml``).
    """
    return experiment_path(name).read_text()


def load_experiment(
    source: str | Path | dict, overrides: list[str] | tuple[str, ...] = ()
) -> Experiment:
    """Read and validate an experiment (a TOML path, a shipped name, or a dict).

    Parameters
    ----------
    source : str, pathlib.Path or dict
        A TOML file, the name of a shipped experiment, or an already parsed document.
    overrides : sequence of str
        ``dotted.key=value`` items applied before validation (as ``--set``).

    Returns
    -------
    Experiment

    Raises
    ------
    ConfigError
        One line naming the field and the accepted values.
    """
    if isinstance(source, dict):
        data, label, stem = source, "<dict>", "experiment"
    else:
        path = Path(source)
        if not path.exists() and not path.suffix and (_data_dir() / f"{path.name}.toml").is_file():
            path = experiment_path(path.name)
        data, label, stem = load_toml(path), str(path), path.stem
    try:
        cfg = validate(EXPERIMENT, apply_overrides(data, list(overrides), EXPERIMENT))
        _cross_check(cfg)
    except ConfigError as exc:
        raise (exc.with_file(label) if label != "<dict>" else exc) from None
    name = cfg["name"] or stem
    cfg["name"] = name
    return Experiment(name=name, config=cfg, source=label)


def _cross_check(cfg: dict) -> None:
    ref = cfg["reference"]
    if ref["type"] == "polynomial" and ref["tf"] <= ref["t0"]:
        raise ConfigError("reference.tf", f"must be > reference.t0 = {ref['t0']}, got {ref['tf']}")
    for key in ("transient", "stationary"):
        a, b = cfg[key]
        if b <= a:
            raise ConfigError(key, f"must be [start, end] with end > start, got [{a}, {b}]")
    ffw = cfg["controller"]["feedforward"]
    if ffw is not None and ffw["mode"] == "online" and ffw["table_rate"] is not None:
        raise ConfigError("controller.feedforward.table_rate", "applies to mode = 'table' only")
    if ffw is None and cfg["controller"]["feedback"] is None:
        raise ConfigError("controller", "needs a feedforward, a feedback, or both")
    if ffw is not None and ffw["learning"] is not None and cfg["controller"]["feedback"] is None:
        raise ConfigError(
            "controller.feedforward.learning",
            "needs a feedback (the funnel is the safeguard and the learning signal)",
        )
    if output_kind(cfg) == "angle" and cfg["bench"]["sensor"] != "ideal":
        raise ConfigError(
            "bench.sensor",
            "the angle output (feedback relative_degree = 2) needs 'ideal' (the encoder chain "
            f"models a velocity measurement), got {cfg['bench']['sensor']!r}",
        )


def dump_experiment(exp: Experiment) -> str:
    """The resolved experiment as TOML text (every default written out).

    Parameters
    ----------
    exp : Experiment
        The experiment.
    """
    return dump_toml(exp.config)


def build_reference(cfg: dict) -> Reference:
    """The reference of a resolved config.

    Parameters
    ----------
    cfg : dict
        A resolved experiment config (:attr:`Experiment.config`).
    """
    r = cfg["reference"]
    if r["type"] == "constant":
        return ConstantReference(r["value"])
    return PolynomialTransition(r["y0"], r["yf"], r["t0"], r["tf"], smoothness=r["smoothness"])


def output_kind(cfg: dict) -> str:
    """The torsional oscillator's output for a resolved config: ``"velocity"`` or ``"angle"``.

    The feedback's ``relative_degree`` selects it (``sampled_funnel`` and ``funnel_r``):
    1 is the paper's output ``phi1'``, 2 the angle ``phi1``; every other config uses the
    velocity.

    Parameters
    ----------
    cfg : dict
        A resolved experiment config (:attr:`Experiment.config`).
    """
    fb = cfg["controller"]["feedback"]
    if fb is not None and fb.get("relative_degree", 1) == 2:
        return "angle"
    return "velocity"


def build_bench(cfg: dict):
    """The simulated bench of a resolved config.

    For the angle output (:func:`output_kind`) the bench's model and plant are the same
    torsional oscillator with ``y = phi1``; the sensor must then be ``"ideal"`` (the
    encoder chain models a velocity measurement).

    Parameters
    ----------
    cfg : dict
        A resolved experiment config (:attr:`Experiment.config`).
    """
    b = dict(cfg["bench"])
    b.pop("preset")
    if b["Fs"] is None:
        b.pop("Fs")
    if b["lag"] == 0:
        b["lag"] = None
    # pass only what differs from the preset, so the bench description keeps the source
    # ("paper", "inferred: ...", "assumed: ...") of every value the file did not change
    changed = {k: v for k, v in b.items() if TORSIONAL_DEFAULTS[k][0] != v}
    bench = torsional_bench(**changed)
    if output_kind(cfg) == "velocity":
        return bench
    if b["sensor"] != "ideal":
        raise ConfigError(
            "bench.sensor",
            "the angle output (feedback relative_degree = 2) needs 'ideal' (the encoder chain "
            f"models a velocity measurement), got {b['sensor']!r}",
        )
    model = torsional_oscillator(b["I1"], b["I2"], b["k"], b["d"], output="angle")
    plant = Plant(model, friction=bench.plant.friction, method=b["method"], substeps=b["substeps"])
    description = dict(bench.description)
    description["output"] = {"value": "phi1", "unit": "rad", "source": "feedback.relative_degree"}
    return dataclasses.replace(bench, model=model, plant=plant, description=description)


def _funnel(fun: dict):
    if fun["type"] == "exponential":
        return ExponentialFunnel(fun["s"], fun["q"], fun["c"])
    return ConstantFunnel(fun["c"])


def _feedback(fb: dict, ref: Reference) -> Controller:
    kind = fb["type"]
    funnel = _funnel(fb["funnel"])
    if kind == "funnel":
        return FunnelController(ref, funnel, on_boundary=fb["on_boundary"], max_gain=fb["max_gain"])
    bandwidth = math.inf if fb["bandwidth"] is None else fb["bandwidth"]
    if kind == "funnel_r":
        return FunnelControllerR(
            ref,
            funnel,
            relative_degree=fb["relative_degree"],
            bandwidth=bandwidth,
            scale=fb["scale"],
            on_boundary=fb["on_boundary"],
            max_gain=fb["max_gain"],
        )
    design = None
    d = fb["design"]
    if d is not None:
        if d["g_max"] < d["g_min"]:
            raise ConfigError(
                "controller.feedback.design.g_max",
                f"must be >= g_min = {d['g_min']}, got {d['g_max']}",
            )
        design = sampled_funnel_design(d["kappa0"], d["g_min"], d["g_max"], funnel, fb["lam"])
    return SampledFunnelController(
        ref,
        funnel,
        lam=fb["lam"],
        beta=fb["beta"],
        design=design,
        relative_degree=fb["relative_degree"],
        bandwidth=bandwidth,
        on_tau_violation=d["on_tau_violation"] if d is not None else "warn",
        on_boundary=fb["on_boundary"],
        max_gain=fb["max_gain"],
    )


def build_controller(cfg: dict, reference: Reference | None = None) -> Controller:
    """The controller of a resolved config.

    A :class:`~servofunnel.core.twodof.TwoDOFController`, or a
    :class:`~servofunnel.core.feedforward.LearningFeedforward` when the feedforward has a
    ``learning`` section.

    Parameters
    ----------
    cfg : dict
        A resolved experiment config (:attr:`Experiment.config`).
    reference : Reference, optional
        The reference to use (default: built from ``cfg``).
    """
    ref = reference or build_reference(cfg)
    rate = float(cfg["rate"])
    c = cfg["controller"]
    ffw_part = None
    f = c["feedforward"]
    if f is not None:
        nominal = torsional_oscillator(**f["model"], output=output_kind(cfg))
        if f["mode"] == "online":
            ffw_part = ServoConstraintFeedforward(
                nominal, ref, 1.0 / rate, method=f["method"], max_iter=f["max_iter"], tol=f["tol"]
            )
        else:
            table_rate = f["table_rate"] or rate
            solver = ServoConstraintFeedforward(
                nominal,
                ref,
                1.0 / table_rate,
                method=f["method"],
                max_iter=f["max_iter"],
                tol=f["tol"],
            )
            ffw_part = FeedforwardTable(
                solver.solve(float(cfg["duration"]) + 2.0 / table_rate),
                interpolation=f["interpolation"],
            )
            ffw_part.reference = ref
            ffw_part.m = ref.m
    fb = c["feedback"]
    fb_part = _feedback(fb, ref) if fb is not None else None
    learn = f["learning"] if f is not None else None
    if learn is not None:
        if fb_part is None:
            raise ConfigError(
                "controller.feedforward.learning",
                "needs a feedback (the funnel is the safeguard and the learning signal)",
            )
        try:
            return LearningFeedforward(
                ffw_part,
                fb_part,
                theta0=(f["f_act"], f["f_fric"]),
                forgetting=learn["forgetting"],
                p0=learn["p0"],
                p_max=learn["p_max"],
                lower=learn["lower"],
                upper=learn["upper"],
                direction_order=0 if output_kind(cfg) == "velocity" else 1,
                v_eps=learn["v_eps"],
                reference=ref,
            )
        except LearningError as exc:
            raise ConfigError("controller.feedforward.learning", str(exc)) from None
    return TwoDOFController(
        ffw_part,
        fb_part,
        f_act=f["f_act"] if f else 1.0,
        f_fric=f["f_fric"] if f else 0.0,
        friction_mode=f["friction_mode"] if f else "constant",
        reference=ref,
    )


def simulate_experiment(exp: Experiment) -> Result:
    """Build and simulate an experiment; the result carries the resolved config.

    Parameters
    ----------
    exp : Experiment
        The experiment.

    Returns
    -------
    Result
    """
    cfg = exp.config
    bench = build_bench(cfg)
    ctrl = build_controller(cfg)
    sim = Simulator(bench, ctrl, cfg["rate"], stop_on_exit=cfg["stop_on_exit"])
    res = sim.run(cfg["duration"], cfg["seed"])
    meta = dict(res.meta)
    meta.update(
        name=exp.name,
        description=cfg["description"],
        group=cfg["group"],
        config=cfg,
        transient=list(cfg["transient"]),
        stationary=list(cfg["stationary"]),
    )
    return Result(
        t=res.t, signals=res.signals, status=res.status, events=list(res.events), meta=meta
    )


def run_experiment(exp: Experiment, out: str | Path, *, figure: bool = True) -> Result:
    """Simulate ``exp`` and write ``out/timeseries.parquet``, ``out/run.json``, a figure.

    Files are written atomically and the directory is marked complete last, so an
    interrupted run never leaves a directory that looks finished.

    Parameters
    ----------
    exp : Experiment
        The experiment.
    out : str or pathlib.Path
        The run directory (created; existing files are replaced).
    figure : bool
        Also draw ``figure.png`` (input, output, error with its funnel).

    Returns
    -------
    Result
    """
    out = Path(out)
    res = simulate_experiment(exp)
    res.save(out, complete=False)
    if figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig = res.plot()
        fig.suptitle(f"{exp.name}: {res.status}")
        with atomic_writer(out / "figure.png") as fh:
            fig.savefig(fh, dpi=110, format="png")
        plt.close(fig)
    mark_complete(out)
    return res


def show_run(directory: str | Path) -> str:
    """Status, events and metrics of a run directory as text.

    Parameters
    ----------
    directory : str or pathlib.Path
        A directory written by :func:`run_experiment`.

    Raises
    ------
    UserError
        If it holds no ``run.json``.
    """
    d = Path(directory)
    if not (d / "run.json").exists():
        raise UserError(f"{d}: not a run directory (no run.json)")
    info = json.loads((d / "run.json").read_text())
    name = (info.get("config") or {}).get("name") or d.name
    lines = [
        f"run: {name}",
        f"status: {info.get('status')}" + ("" if is_complete(d) else " (incomplete directory)"),
    ]
    for ev in info.get("events", []):
        lines.append(f"event: {ev.get('kind')} at t = {ev.get('t')} s: {ev.get('message')}")
    for k, v in (info.get("metrics") or {}).items():
        lines.append(f"{k}: {np.nan if v is None else v:.6g}")
    return "\n".join(lines) + "\n"
