"""From a validated experiment file to a bench, a controller, a run, and its files.

Each kind a file can name (reference type, funnel type, feedback type, feedforward mode,
bench preset) maps to its builder in one registry (:data:`REFERENCES`, :data:`FUNNELS`,
:data:`FEEDBACKS`, :data:`FEEDFORWARD_MODES`, :data:`BENCH_PRESETS`; cf. scipy's
``solve_ivp`` ``METHODS``): a new kind is one schema entry and one registry entry.

Every error a builder meets on values that passed the schema (a bench that cannot be
built, a reference no rest state is consistent with, a lookup table whose Newton step
fails, a sampling time above the design's bound) becomes a
:class:`~servofunnel.config.schema.ConfigError` naming the config path, so
``servofunnel validate`` (which builds both, :func:`check_experiment`) rejects whatever
``servofunnel run`` would.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from servofunnel.config.schema import ConfigError, apply_overrides, dump_toml, load_toml, validate
from servofunnel.core.feedforward import (
    FeedforwardTable,
    HeldInputFeedforward,
    IllPosedOutput,
    InconsistentInitialValues,
    LearningError,
    LearningFeedforward,
    NewtonFailure,
    ServoConstraintFeedforward,
)
from servofunnel.core.protocols import Controller
from servofunnel.core.reference import ConstantReference, PolynomialTransition, Reference
from servofunnel.core.systems import torsional_oscillator, torsional_relocated
from servofunnel.core.twodof import TwoDOFController
from servofunnel.errors import UserError
from servofunnel.experiments.catalog import (
    _data_dir,
    experiment_path,
    experiment_text,
    list_experiments,
)
from servofunnel.experiments.custom import (
    build_custom_bench,
    nominal_model,
    resolve_custom,
    split_custom,
)
from servofunnel.experiments.excitation import SIGNAL_BUILDERS, OpenLoopInput, build_signal
from servofunnel.experiments.feedbacks import FEEDBACKS, FUNNELS, build_feedback
from servofunnel.experiments.inversion import check_stable_inversion, stable_inversion_ffw
from servofunnel.experiments.runs import (
    DEFAULT_MAX_MEMORY,
    check_disk,
    check_memory,
    estimate_run_size,
    prepare_out,
    show_run,
    write_run,
)
from servofunnel.experiments.schema import EXPERIMENT
from servofunnel.sim.bench.plant import Plant
from servofunnel.sim.bench.presets import DRIVE_TRAIN_DEFAULTS, TORSIONAL_DEFAULTS, torsional_bench
from servofunnel.sim.metrics import run_windows
from servofunnel.sim.results import Result
from servofunnel.sim.simulator import Simulator

__all__ = [
    "BENCH_PRESETS",
    "DEFAULT_MAX_MEMORY",
    "FEEDBACKS",
    "FEEDFORWARD_MODES",
    "FUNNELS",
    "REFERENCES",
    "Experiment",
    "build_bench",
    "build_controller",
    "build_reference",
    "check_experiment",
    "dump_experiment",
    "estimate_run_size",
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
    max_memory : float
        The memory limit in bytes it was checked against (passed on to the simulator).
    """

    name: str
    config: dict[str, Any]
    source: str = ""
    max_memory: float = DEFAULT_MAX_MEMORY

    @property
    def rate(self) -> float:
        return float(self.config["rate"])

    @property
    def duration(self) -> float:
        return float(self.config["duration"])


def load_experiment(
    source: str | Path | dict,
    overrides: list[str] | tuple[str, ...] = (),
    *,
    max_memory: float = DEFAULT_MAX_MEMORY,
) -> Experiment:
    """Read and validate an experiment (a TOML path, a shipped name, or a dict).

    Parameters
    ----------
    source : str, pathlib.Path or dict
        A TOML file, the name of a shipped experiment, or an already parsed document.
    overrides : sequence of str
        ``dotted.key=value`` items applied before validation (as ``--set``).
    max_memory : float
        Refuse a run whose memory estimate (:func:`estimate_run_size`) exceeds this many
        bytes (default :data:`DEFAULT_MAX_MEMORY`; ``math.inf``: no limit).

    Returns
    -------
    Experiment

    Raises
    ------
    ConfigError
        One line naming the field and the accepted values.

    Notes
    -----
    This checks the schema and the relations between fields (cheap, no model is built).
    :func:`check_experiment` also builds the bench and the controller.
    """
    if isinstance(source, dict):
        data, label, stem = source, "<dict>", "experiment"
    else:
        path = Path(source)
        if not path.exists() and not path.suffix and (_data_dir() / f"{path.name}.toml").is_file():
            path = experiment_path(path.name)
        data, label, stem = load_toml(path), str(path), path.stem
    try:
        data, parts, overrides = split_custom(data, list(overrides))
        cfg = validate(EXPERIMENT, apply_overrides(data, overrides, EXPERIMENT))
        resolve_custom(cfg, data, parts)
        _cross_check(cfg, max_memory)
    except ConfigError as exc:
        raise (exc.with_file(label) if label != "<dict>" else exc) from None
    name = cfg["name"] or stem
    cfg["name"] = name
    return Experiment(name=name, config=cfg, source=label, max_memory=max_memory)


def _cross_check(cfg: dict, max_memory: float = DEFAULT_MAX_MEMORY) -> None:
    ref = cfg["reference"]
    if ref["type"] == "polynomial" and ref["tf"] <= ref["t0"]:
        raise ConfigError("reference.tf", f"must be > reference.t0 = {ref['t0']}, got {ref['tf']}")
    rate, duration = float(cfg["rate"]), float(cfg["duration"])
    settle = ref["tf"] if ref["type"] == "polynomial" else None
    for key, window in zip(("transient", "stationary"), run_windows(duration, settle)):
        if cfg[key] is None:
            cfg[key] = list(window)
            continue
        a, b = cfg[key]
        if b <= a:
            raise ConfigError(key, f"must be [start, end] with end > start, got [{a}, {b}]")
        if a >= duration:
            raise ConfigError(
                key,
                f"[{a:g}, {b:g}] s starts after the run (duration = {duration:g} s): its "
                "metrics would be NaN; leave it out to derive it from the run",
            )
    if rate * duration < 1.0:
        raise ConfigError(
            "rate",
            f"rate x duration = {rate * duration:.3g}: the run must have at least 2 samples "
            f"(rate >= 1 / duration = {1.0 / duration:.6g} Hz)",
        )
    bench = cfg["bench"]
    filtered = bench["sensor"] == "encoder" and bench["filter"] != "none"
    if filtered and bench["cutoff_hz"] >= rate / 2:
        raise ConfigError(
            "bench.cutoff_hz",
            f"must be below the Nyquist frequency rate / 2 = {rate / 2:.6g} Hz, "
            f"got {bench['cutoff_hz']}",
        )
    check_memory(cfg, max_memory)
    ffw = cfg["controller"]["feedforward"]
    if ffw is not None and ffw["mode"] == "online" and ffw["table_rate"] is not None:
        raise ConfigError("controller.feedforward.table_rate", "applies to mode = 'table' only")
    if ffw is not None and ffw["method"] != "held":
        for key, neutral in (("held_method", "auto"), ("compensate", "none")):
            if ffw[key] != neutral:
                raise ConfigError(
                    f"controller.feedforward.{key}",
                    f"applies to method = 'held' only, got method = {ffw['method']!r}",
                )
    if ffw is not None and ffw["compensate"] == "bench" and bench.get("current_loop_hz"):
        raise ConfigError(
            "controller.feedforward.compensate",
            "'bench' compensates a first-order lag (bench.lag) and a delay (bench.delay); "
            f"bench.current_loop_hz = {bench['current_loop_hz']:g} (a second-order current "
            "loop) is not modelled",
        )
    if ffw is not None and ffw["method"] == "held":
        if ffw["mode"] == "stable_inversion":
            raise ConfigError(
                "controller.feedforward.method",
                "'held' applies to mode = 'online' or 'table', not 'stable_inversion'",
            )
        if ffw["table_rate"] is not None and ffw["table_rate"] != rate:
            raise ConfigError(
                "controller.feedforward.table_rate",
                f"with method = 'held' the table holds the loop's samples: must equal rate = "
                f"{rate:g}, got {ffw['table_rate']:g}",
            )
    if ffw is not None:
        check_stable_inversion(cfg, ffw, output_kind(cfg))
    if cfg["controller"].get("open_loop") is not None:  # excitation: nothing else may act
        if ffw is not None or cfg["controller"]["feedback"] is not None:
            raise ConfigError("controller.open_loop", "excludes feedforward and feedback")
    elif ffw is None and cfg["controller"]["feedback"] is None:
        raise ConfigError("controller", "needs a feedforward, a feedback, both, or open_loop")
    if ffw is not None and ffw["learning"] is not None and cfg["controller"]["feedback"] is None:
        raise ConfigError(
            "controller.feedforward.learning",
            "needs a feedback (the funnel is the safeguard and the learning signal)",
        )
    fb = cfg["controller"]["feedback"]
    if fb is not None and fb["type"] == "sampled_funnel" and fb["design"] is not None:
        d = fb["design"]
        if d["g_max"] < d["g_min"]:
            raise ConfigError(
                "controller.feedback.design.g_max",
                f"must be >= g_min = {d['g_min']}, got {d['g_max']}",
            )
    if cfg.get("model") is None:
        if fb is not None and fb.get("relative_degree", 1) > 2:
            raise ConfigError(
                "controller.feedback.relative_degree",
                f"the torsional preset has outputs of relative degree 1 and 2, got "
                f"{fb['relative_degree']} (a [model] section allows any)",
            )
        if output_kind(cfg) == "angle" and cfg["bench"]["sensor"] != "ideal":
            raise ConfigError(
                "bench.sensor",
                "the angle output (feedback relative_degree = 2) needs 'ideal' (the encoder "
                f"chain models a velocity measurement), got {cfg['bench']['sensor']!r}",
            )


def check_experiment(exp: Experiment) -> tuple[Any, Controller]:
    """Build the bench and the controller of ``exp`` and reset the controller, as a run does.

    ``servofunnel validate`` calls it, so a file that validates does not fail later in
    ``run`` on its values.

    Parameters
    ----------
    exp : Experiment
        A loaded experiment.

    Returns
    -------
    (Bench, Controller)
        Ready to simulate (the controller reset to ``t = 0``).

    Raises
    ------
    ConfigError
        Naming the config path whose value makes the build fail.
    """
    cfg = exp.config
    try:
        bench = build_bench(cfg)
        ctrl = build_controller(cfg)
        _reset(ctrl, cfg)
    except ConfigError as exc:
        raise (exc.with_file(exp.source) if exp.source not in ("", "<dict>") else exc) from None
    return bench, ctrl


def _reset(ctrl: Controller, cfg: dict) -> None:
    dt = 1.0 / float(cfg["rate"])
    try:
        ctrl.reset(0.0, dt)
        ctrl.sample_block(dt)  # what the simulator builds first
    except InconsistentInitialValues as exc:
        raise ConfigError("reference", f"the feedforward cannot start on it: {exc}") from None
    except ConfigError:
        raise
    except UserError as exc:
        raise ConfigError("controller", str(exc)) from None


def dump_experiment(exp: Experiment) -> str:
    """The resolved experiment as TOML text (every default written out).

    Parameters
    ----------
    exp : Experiment
        The experiment.
    """
    return dump_toml(exp.config)


REFERENCES: dict[str, Callable[[dict], Reference]] = {
    "polynomial": lambda r: PolynomialTransition(
        r["y0"], r["yf"], r["t0"], r["tf"], smoothness=r["smoothness"]
    ),
    "polynomial_vector": lambda r: PolynomialTransition(
        r["y0"], r["yf"], r["t0"], r["tf"], smoothness=r["smoothness"]
    ),
    "constant": lambda r: ConstantReference(r["value"]),
    **SIGNAL_BUILDERS,  # sine, multisine, chirp, spline (servofunnel.experiments.excitation)
}
"""Reference ``type`` -> builder from the resolved ``[reference]`` section."""


def build_reference(cfg: dict) -> Reference:
    """The reference of a resolved config (built by :data:`REFERENCES`).

    Parameters
    ----------
    cfg : dict
        A resolved experiment config (:attr:`Experiment.config`).
    """
    r = cfg["reference"]
    return REFERENCES[r["type"]](r)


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


def _torsional_bench(cfg: dict):
    b = dict(cfg["bench"])
    b.pop("preset")
    if b["Fs"] is None:
        b.pop("Fs")
    if b["lag"] == 0:
        b["lag"] = None
    # pass only what differs from the preset, so the bench description keeps the source
    # ("paper", "inferred: ...", "assumed: ...") of every value the file did not change
    defaults = {**TORSIONAL_DEFAULTS, **DRIVE_TRAIN_DEFAULTS}
    # an explicit Fs is kept even if it equals the default 2 N m (else it followed Fc)
    changed = {k: v for k, v in b.items() if defaults[k][0] != v or k == "Fs"}
    if b["encoder"] == "rotor" and b["rotor_fraction"] == 0:
        raise ConfigError("bench.encoder", "'rotor' needs bench.rotor_fraction > 0")
    if "lag" in changed and b["current_loop_hz"] is not None:
        raise ConfigError("bench.lag", "give either lag or current_loop_hz, not both")
    if output_kind(cfg) == "angle" and (b["rotor_fraction"] > 0 or b["cog_amplitude"] > 0):
        key = "rotor_fraction" if b["rotor_fraction"] > 0 else "cog_amplitude"
        raise ConfigError(f"bench.{key}", "must be 0 with the angle output (two masses only)")
    try:
        bench = torsional_bench(**changed)
    except (UserError, ValueError) as exc:
        # name the field when the file changed one value; else the section
        path = f"bench.{next(iter(changed))}" if len(changed) == 1 else "bench"
        raise ConfigError(path, f"no valid bench with this value: {exc}") from None
    if output_kind(cfg) == "velocity":
        return bench
    model = torsional_oscillator(b["I1"], b["I2"], b["k"], b["d"], output="angle")
    plant = Plant(model, friction=bench.plant.friction, method=b["method"], substeps=b["substeps"])
    description = dict(bench.description)
    description["output"] = {"value": "phi1", "unit": "rad", "source": "feedback.relative_degree"}
    return dataclasses.replace(bench, model=model, plant=plant, description=description)


BENCH_PRESETS: dict[str, Callable[[dict], Any]] = {
    "torsional": _torsional_bench,
    "custom": build_custom_bench,
}
"""Bench ``preset`` -> builder from the resolved config."""


def build_bench(cfg: dict):
    """The simulated bench of a resolved config (built by :data:`BENCH_PRESETS`).

    For the angle output (:func:`output_kind`) the bench's model and plant are the same
    torsional oscillator with ``y = phi1``; the sensor must then be ``"ideal"`` (the
    encoder chain models a velocity measurement).

    Parameters
    ----------
    cfg : dict
        A resolved experiment config (:attr:`Experiment.config`).

    Raises
    ------
    ConfigError
        If the values give no valid bench (naming the field where one was changed).
    """
    if (
        cfg.get("model") is None
        and output_kind(cfg) == "angle"
        and cfg["bench"]["sensor"] != "ideal"
    ):
        raise ConfigError(
            "bench.sensor",
            "the angle output (feedback relative_degree = 2) needs 'ideal' (the encoder chain "
            f"models a velocity measurement), got {cfg['bench']['sensor']!r}",
        )
    return BENCH_PRESETS[cfg["bench"]["preset"]](cfg)


def _held_actuator(f: dict, cfg: dict) -> dict:
    """``delay`` and ``lag`` of :class:`HeldInputFeedforward` for ``compensate``."""
    if f["compensate"] != "bench":
        return {}
    b = cfg["bench"]
    return {"delay": int(b["delay"]), "lag": float(b["lag"]) or None}


def _solver(f: dict, nominal: Any, ref: Reference, rate: float, cfg: dict) -> Any:
    try:
        if f["method"] == "held":
            return HeldInputFeedforward(
                nominal,
                ref,
                1.0 / rate,
                method=None if f["held_method"] == "auto" else f["held_method"],
                max_iter=f["max_iter"],
                tol=f["tol"],
                **_held_actuator(f, cfg),
            )
        return ServoConstraintFeedforward(
            nominal, ref, 1.0 / rate, method=f["method"], max_iter=f["max_iter"], tol=f["tol"]
        )
    except InconsistentInitialValues as exc:
        raise ConfigError("reference", f"the feedforward cannot start on it: {exc}") from None
    except IllPosedOutput as exc:  # e.g. the single-input crane: the cause in one line
        raise ConfigError("controller.feedforward", str(exc)) from None
    except ValueError as exc:  # held: a reference without the derivatives it needs, ...
        if f["method"] != "held":
            raise
        key = "held_method" if f["held_method"] != "auto" else "method"
        raise ConfigError(f"controller.feedforward.{key}", f"'held': {exc}") from None


def _online_ffw(f: dict, nominal: Any, ref: Reference, cfg: dict) -> Any:
    return _solver(f, nominal, ref, float(cfg["rate"]), cfg)


def _table_ffw(f: dict, nominal: Any, ref: Reference, cfg: dict) -> Any:
    table_rate = f["table_rate"] or float(cfg["rate"])
    solver = _solver(f, nominal, ref, table_rate, cfg)
    try:
        traj = solver.solve(float(cfg["duration"]) + 2.0 / table_rate)
    except NewtonFailure as exc:
        raise ConfigError(
            "controller.feedforward",
            f"the lookup table cannot be solved: {exc} (raise tol or max_iter)",
        ) from None
    except InconsistentInitialValues as exc:
        raise ConfigError("reference", f"the feedforward cannot start on it: {exc}") from None
    table = FeedforwardTable(traj, interpolation=f["interpolation"])
    table.reference = ref
    table.m = ref.m
    return table


FEEDFORWARD_MODES: dict[str, Callable[[dict, Any, Reference, dict], Any]] = {
    "online": _online_ffw,
    "table": _table_ffw,
    "stable_inversion": stable_inversion_ffw,
}
"""Feedforward ``mode`` -> builder ``(section, nominal model, reference, config)``."""


def build_controller(cfg: dict, reference: Reference | None = None) -> Controller:
    """The controller of a resolved config.

    A :class:`~servofunnel.core.twodof.TwoDOFController`, or a
    :class:`~servofunnel.core.feedforward.LearningFeedforward` when the feedforward has a
    ``learning`` section. Parts are built by :data:`FEEDFORWARD_MODES`, :data:`FEEDBACKS`
    and :data:`FUNNELS`.

    Parameters
    ----------
    cfg : dict
        A resolved experiment config (:attr:`Experiment.config`).
    reference : Reference, optional
        The reference to use (default: built from ``cfg``).

    Raises
    ------
    ConfigError
        Naming the config path whose value makes a part fail to build.
    """
    c = cfg["controller"]
    if c.get("open_loop") is not None:
        return OpenLoopInput(build_signal(c["open_loop"]))
    ref = reference or build_reference(cfg)
    ffw_part = None
    f = c["feedforward"]
    if f is not None:
        if cfg.get("model") is not None:
            nominal = nominal_model(cfg)
        elif f["output_lambda"] is not None:
            nominal = torsional_relocated(f["output_lambda"], **f["model"])
        else:
            nominal = torsional_oscillator(**f["model"], output=output_kind(cfg))
        ffw_part = FEEDFORWARD_MODES[f["mode"]](f, nominal, ref, cfg)
        if f["mode"] == "stable_inversion":
            # the feedback acts on the measured (collocated) phi1', whose reference is the
            # inverse model's: the run's y_ref and e are those of phi1'
            ref = ffw_part.reference
    fb = c["feedback"]
    fb_part = build_feedback(fb, ref) if fb is not None else None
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
                direction_order=(c["feedback"] or {}).get("relative_degree", 1) - 1,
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


def simulate_experiment(exp: Experiment, built: tuple[Any, Controller] | None = None) -> Result:
    """Build and simulate an experiment; the result carries the resolved config.

    Parameters
    ----------
    exp : Experiment
        The experiment.
    built : (Bench, Controller), optional
        What :func:`check_experiment` returned for ``exp`` (default: built here).

    Returns
    -------
    Result
        With ``meta`` holding the name, description, group, resolved ``config`` and the
        metric windows.

    Raises
    ------
    ConfigError
        If the bench or the controller cannot be built (see :func:`check_experiment`).
    """
    cfg = exp.config
    bench, ctrl = built if built is not None else check_experiment(exp)
    sim = Simulator(
        bench, ctrl, cfg["rate"], stop_on_exit=cfg["stop_on_exit"], max_memory=exp.max_memory
    )
    t_pre = float(getattr(getattr(ctrl, "feedforward", None), "t_pre", 0.0) or 0.0)
    res = sim.run(cfg["duration"], cfg["seed"], t_pre=t_pre)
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

    The output directory is checked before the simulation, the run is written into a
    staging directory and put in place complete (the policy of
    :mod:`servofunnel.experiments.runs`), so an
    interrupted run never leaves a directory that looks finished. The output directory,
    then the bench and the controller (:func:`~.build.check_experiment`) are checked
    before anything is simulated.

    Parameters
    ----------
    exp : Experiment
        The experiment.
    out : str or pathlib.Path
        The run directory: new, empty, or holding a previous run (which is replaced).
    figure : bool
        Also draw ``figure.png`` (input, output, error with its funnel).

    Returns
    -------
    Result

    Raises
    ------
    UserError
        If ``out`` cannot take a run (before anything is simulated), or the experiment's
        bench or controller cannot be built.
    """
    target = prepare_out(out)
    check_disk(target, estimate_run_size(exp.config)[1])
    built = check_experiment(exp)
    res = simulate_experiment(exp, built)
    write_run(res, target, name=exp.name, figure=figure)
    return res
