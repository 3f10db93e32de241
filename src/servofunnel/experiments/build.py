"""From a validated experiment file to a bench, a controller, a run, and its files."""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..bench.presets import torsional_bench
from ..combined import TwoDOFController
from ..errors import UserError
from ..feedback import ConstantFunnel, ExponentialFunnel, FunnelController
from ..feedforward import FeedforwardTable, ServoConstraintFeedforward
from ..io import atomic_writer, is_complete, mark_complete
from ..reference import ConstantReference, PolynomialTransition, Reference
from ..results import Result
from ..sim import Simulator
from ..systems import torsional_oscillator
from .config import ConfigError, apply_overrides, dump_toml, load_toml, validate
from .schema import EXPERIMENT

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
    "run_experiment",
    "show_run",
    "simulate_experiment",
]


@dataclass(frozen=True)
class Experiment:
    """A validated experiment: its name, resolved config and source file."""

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
    """Path of a shipped experiment file (``name`` with or without ``.toml``)."""
    stem = name[:-5] if name.endswith(".toml") else name
    f = _data_dir() / f"{stem}.toml"
    if not f.is_file():
        known = ", ".join(n for n, _ in list_experiments())
        raise UserError(f"experiment {name!r}: no such shipped file (known: {known})")
    return Path(str(f))


def experiment_text(name: str) -> str:
    """The text of a shipped experiment file, to copy and edit."""
    return experiment_path(name).read_text()


def load_experiment(
    source: str | Path | dict, overrides: list[str] | tuple[str, ...] = ()
) -> Experiment:
    """Read and validate an experiment (a TOML path, a shipped name, or a dict).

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


def dump_experiment(exp: Experiment) -> str:
    """The resolved experiment as TOML text (every default written out)."""
    return dump_toml(exp.config)


def build_reference(cfg: dict) -> Reference:
    """The reference of a resolved config."""
    r = cfg["reference"]
    if r["type"] == "constant":
        return ConstantReference(r["value"])
    return PolynomialTransition(r["y0"], r["yf"], r["t0"], r["tf"], smoothness=r["smoothness"])


def build_bench(cfg: dict):
    """The simulated bench of a resolved config."""
    b = dict(cfg["bench"])
    b.pop("preset")
    if b["Fs"] is None:
        b.pop("Fs")
    if b["lag"] == 0:
        b["lag"] = None
    return torsional_bench(**b)


def build_controller(cfg: dict, reference: Reference | None = None) -> TwoDOFController:
    """The two-degree-of-freedom controller of a resolved config."""
    ref = reference or build_reference(cfg)
    rate = float(cfg["rate"])
    c = cfg["controller"]
    ffw_part = None
    f = c["feedforward"]
    if f is not None:
        nominal = torsional_oscillator(**f["model"])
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
    fb_part = None
    fb = c["feedback"]
    if fb is not None:
        fun = fb["funnel"]
        funnel = (
            ExponentialFunnel(fun["s"], fun["q"], fun["c"])
            if fun["type"] == "exponential"
            else ConstantFunnel(fun["c"])
        )
        fb_part = FunnelController(
            ref, funnel, on_boundary=fb["on_boundary"], max_gain=fb["max_gain"]
        )
    return TwoDOFController(
        ffw_part,
        fb_part,
        f_act=f["f_act"] if f else 1.0,
        f_fric=f["f_fric"] if f else 0.0,
        friction_mode=f["friction_mode"] if f else "constant",
        reference=ref,
    )


def simulate_experiment(exp: Experiment) -> Result:
    """Build and simulate an experiment; the result carries the resolved config."""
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
    """Status, events and metrics of a run directory as text."""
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
