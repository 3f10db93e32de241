"""Your own system in an experiment file: a ``[model]`` section and a bench composed in the file.

.. code-block:: toml

    [model]                                   # a shipped system by name ...
    system = "mass_spring_chain"
    params = { n_masses = 3, masses = [0.1, 0.05, 0.08], stiffness = [20.0, 15.0],
               damping = [0.02, 0.02], output = "last_velocity", anchored = false }
    # ... or any factory returning a MultibodyModel:
    # factory = "mypackage.models:three_mass"

    [bench]
    preset = "custom"                         # composed from [model] and the keys below
    gain = 10.0                               # N m per input unit
    sensor = "encoder"
    sensor_coordinate = "q0"                  # the encoder's coordinate (by name)

    [[bench.friction]]                        # friction elements on named coordinates
    coordinate = "q0"
    Fc = 0.5

    [controller.feedforward.model]            # the nominal model: factory parameters that
    stiffness = [21.0, 15.0]                  # differ from [model.params]

Every key is checked: ``params`` (and the feedforward's nominal ``model``) must be keyword
parameters of the factory (its signature), the torsional bench's own values (``I1``,
``I2``, ``k``, ``d``) are errors on a custom bench, a friction element or the encoder must
name a coordinate of the model. The resolved config keeps the ``[model]`` section and the
saved run records every bench value with the source ``"experiment file"``.
"""

from __future__ import annotations

import copy
import importlib
import inspect
import tomllib
from collections.abc import Callable, Mapping
from typing import Any

from servofunnel.config.schema import ConfigError
from servofunnel.core.model import MultibodyModel
from servofunnel.core.systems import (
    cart_pendulum_crane,
    mass_spring_chain,
    planar_crane,
    torsional_oscillator,
)
from servofunnel.core.systems.nonminimum import passive_joint_arm
from servofunnel.core.systems.three_mass import three_mass_chain

__all__ = [
    "CUSTOM_BENCH_KEYS",
    "SYSTEMS",
    "apply_experiment_overrides",
    "build_custom_bench",
    "build_model",
    "check_model_section",
    "nominal_model",
    "resolve_custom",
    "split_custom",
]

SYSTEMS: dict[str, Callable[..., MultibodyModel]] = {
    "torsional_oscillator": torsional_oscillator,
    "mass_spring_chain": mass_spring_chain,
    "three_mass_chain": three_mass_chain,
    "planar_crane": planar_crane,
    "cart_pendulum_crane": cart_pendulum_crane,
    "passive_joint_arm": passive_joint_arm,
}
"""Shipped systems by name (``[model] system = NAME``)."""

CUSTOM_BENCH_KEYS = (
    "gain",
    "saturation",
    "lag",
    "delay",
    "sensor",
    "counts_per_rev",
    "filter",
    "cutoff_hz",
    "noise_std",
    "method",
    "substeps",
)
"""Keys of ``[bench]`` that a custom bench uses (with ``sensor_coordinate`` and ``friction``)."""

_TORSIONAL_ONLY = ("I1", "I2", "k", "d", "Fc", "Fs", "vs", "viscous")
_FRICTION_KEYS = {"coordinate": str, "Fc": float, "Fs": float, "vs": float, "viscous": float}
_SOURCE = "experiment file"


def _factory(section: Mapping[str, Any]) -> tuple[str, Callable[..., MultibodyModel]]:
    system, factory = section.get("system"), section.get("factory")
    if (system is None) == (factory is None):
        raise ConfigError("model", "needs exactly one of system = NAME or factory = 'module:fn'")
    if system is not None:
        if not isinstance(system, str) or system not in SYSTEMS:
            raise ConfigError(
                "model.system", f"must be one of {', '.join(SYSTEMS)}, got {system!r}"
            )
        return system, SYSTEMS[system]
    if not isinstance(factory, str) or factory.count(":") != 1:
        raise ConfigError("model.factory", f"must be 'package.module:function', got {factory!r}")
    mod, fn = factory.split(":")
    try:
        obj = getattr(importlib.import_module(mod), fn)
    except ImportError as exc:
        raise ConfigError("model.factory", f"cannot import {mod!r} ({exc})") from None
    except AttributeError:
        raise ConfigError("model.factory", f"module {mod!r} has no {fn!r}") from None
    except Exception as exc:  # the user's module failed while importing
        raise ConfigError(
            "model.factory", f"importing {mod!r} failed: {type(exc).__name__}: {exc}"
        ) from None
    if not callable(obj):
        raise ConfigError("model.factory", f"{factory!r} is not callable")
    return factory, obj


def _check_params(fn: Callable[..., Any], params: Any, where: str) -> dict[str, Any]:
    if params is None:
        return {}
    if not isinstance(params, Mapping):
        raise ConfigError(where, f"must be a table of keyword parameters, got {params!r}")
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):  # pragma: no cover - builtins without a signature
        return dict(params)
    takes_any = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
    names = [
        n for n, p in sig.parameters.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    ]
    for k in params:
        if k not in names and not takes_any:
            raise ConfigError(
                f"{where}.{k}", f"not a parameter of the model factory (known: {', '.join(names)})"
            )
    return dict(params)


def check_model_section(section: Any) -> dict[str, Any]:
    """Validate a ``[model]`` section and build the model once; the resolved section.

    Parameters
    ----------
    section : mapping
        The raw section: ``system`` or ``factory``, and ``params``.

    Returns
    -------
    dict
        ``{"system": ..., "factory": ..., "params": {...}}`` (the absent one ``None``).

    Raises
    ------
    ConfigError
        Naming ``model.*``: unknown keys, an unknown system, a factory that cannot be
        imported, parameters it does not take, or a model it cannot build.
    """
    if not isinstance(section, Mapping):
        raise ConfigError("model", f"must be a table, got {section!r}")
    for k in section:
        if k not in ("system", "factory", "params"):
            raise ConfigError(f"model.{k}", "unknown key (known: system, factory, params)")
    _, fn = _factory(section)
    params = _check_params(fn, section.get("params"), "model.params")
    out = {"system": section.get("system"), "factory": section.get("factory"), "params": params}
    build_model(out)
    return out


def build_model(section: Mapping[str, Any], overrides: Mapping[str, Any] | None = None):
    """The model of a resolved ``[model]`` section (``overrides`` on top of its params).

    Parameters
    ----------
    section : mapping
        From :func:`check_model_section`.
    overrides : mapping, optional
        Keyword parameters replacing those of ``params`` (the feedforward's nominal model).

    Raises
    ------
    ConfigError
        If the factory fails or does not return a :class:`MultibodyModel`.
    """
    label, fn = _factory(section)
    kwargs = {**section.get("params", {}), **dict(overrides or {})}
    try:
        model = fn(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError("model.params", f"{label}: {exc}") from None
    except Exception as exc:  # the user's factory failed otherwise
        raise ConfigError("model", f"{label} failed: {type(exc).__name__}: {exc}") from None
    if not isinstance(model, MultibodyModel):
        raise ConfigError(
            "model", f"{label} must return a MultibodyModel, got {type(model).__name__}"
        )
    return model


def nominal_model(cfg: Mapping[str, Any]):
    """The feedforward's nominal model of a custom-model config.

    Parameters
    ----------
    cfg : mapping
        A resolved config with a ``model`` section; ``controller.feedforward.model`` holds
        the factory parameters that differ from ``model.params``.
    """
    ffw = cfg["controller"]["feedforward"] or {}
    try:
        return build_model(cfg["model"], ffw.get("model") or {})
    except ConfigError as exc:
        raise ConfigError("controller.feedforward.model", exc.message) from None


def _coordinate(model: MultibodyModel, name: Any, where: str) -> str:
    if not isinstance(name, str) or name not in model.coordinate_names:
        raise ConfigError(
            where,
            f"must name a coordinate of the model ({', '.join(model.coordinate_names)})"
            f", got {name!r}",
        )
    return name


def _refuse_torsional_keys(raw_bench: Mapping[str, Any]) -> None:
    for k in raw_bench:
        if k in _TORSIONAL_ONLY:
            raise ConfigError(
                f"bench.{k}",
                "belongs to the torsional preset; a custom bench takes its model values from "
                "[model.params] and friction from [[bench.friction]]",
            )


def check_custom_bench(raw_bench: Mapping[str, Any], model: MultibodyModel) -> dict[str, Any]:
    """Check the custom-only parts of ``[bench]``: no torsional values, friction, sensor.

    Parameters
    ----------
    raw_bench : mapping
        The ``[bench]`` table as written (before defaults).
    model : MultibodyModel
        The model of ``[model]``.

    Returns
    -------
    dict
        ``{"friction": [...], "sensor_coordinate": name}`` resolved.
    """
    _refuse_torsional_keys(raw_bench)
    elements = raw_bench.get("friction", [])
    if not isinstance(elements, list):
        raise ConfigError("bench.friction", "must be a list of tables ([[bench.friction]])")
    friction = []
    for i, el in enumerate(elements):
        where = f"bench.friction[{i}]"
        if not isinstance(el, Mapping):
            raise ConfigError(where, f"must be a table, got {el!r}")
        for k, v in el.items():
            typ = _FRICTION_KEYS.get(k)
            if typ is None:
                raise ConfigError(
                    f"{where}.{k}", f"unknown key (known: {', '.join(_FRICTION_KEYS)})"
                )
            if typ is float and (isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0):
                raise ConfigError(f"{where}.{k}", f"must be a number >= 0, got {v!r}")
        if "coordinate" not in el or "Fc" not in el:
            raise ConfigError(where, "needs coordinate and Fc")
        _coordinate(model, el["coordinate"], f"{where}.coordinate")
        friction.append({k: (float(v) if k != "coordinate" else v) for k, v in el.items()})
    coord = raw_bench.get("sensor_coordinate", model.coordinate_names[0])
    _coordinate(model, coord, "bench.sensor_coordinate")
    return {"friction": friction, "sensor_coordinate": coord}


def build_custom_bench(cfg: Mapping[str, Any]):
    """The bench of a config with a ``[model]`` section and ``bench.preset = "custom"``.

    Parameters
    ----------
    cfg : mapping
        A resolved config.

    Returns
    -------
    Bench
        With a ``description`` of every value (model, its parameters, actuator, sensor,
        friction elements) and the source ``"experiment file"`` (or ``"default"``).
    """
    from servofunnel.sim.bench import Actuator, Bench, IdealSensor, Plant
    from servofunnel.sim.bench.friction import CoulombFriction
    from servofunnel.sim.bench.sensors import EncoderVelocitySensor, LowPassFilter

    b = cfg["bench"]
    model = build_model(cfg["model"])
    try:
        friction = [CoulombFriction(**el) for el in b["friction"]]
        plant = Plant(model, friction=friction, method=b["method"], substeps=b["substeps"])
        actuator = Actuator(
            gain=b["gain"], saturation=b["saturation"], lag=b["lag"] or None, delay=b["delay"]
        )
        if b["sensor"] == "ideal":
            sensor: Any = IdealSensor(noise_std=b["noise_std"])
        else:
            filt = None if b["filter"] == "none" else LowPassFilter(b["filter"], b["cutoff_hz"])
            sensor = EncoderVelocitySensor(
                coordinate=b["sensor_coordinate"],
                counts_per_rev=b["counts_per_rev"],
                filter=filt,
                noise_std=b["noise_std"],
            )
    except (ValueError, TypeError) as exc:
        raise ConfigError("bench", f"no valid custom bench: {exc}") from None
    from servofunnel.experiments.schema import EXPERIMENT

    defaults = {
        k: getattr(f, "default", None) for k, f in EXPERIMENT.fields["bench"].fields.items()
    }
    desc: dict[str, dict[str, Any]] = {
        "model": {"value": cfg["model"]["system"] or cfg["model"]["factory"], "source": _SOURCE}
    }
    for name, value in zip(model.param_names, plant.p):
        desc[f"model.{name}"] = {"value": float(value), "source": _SOURCE}
    for k in (*CUSTOM_BENCH_KEYS, "sensor_coordinate"):
        default = defaults.get(k)
        same = b[k] == default or (k == "sensor_coordinate" and default is None)
        desc[k] = {"value": b[k], "source": "default (as torsional_bench)" if same else _SOURCE}
    for i, el in enumerate(b["friction"]):
        for k, v in el.items():
            desc[f"friction[{i}].{k}"] = {"value": v, "source": _SOURCE}
    return Bench(model=model, plant=plant, actuator=actuator, sensor=sensor, description=desc)


def _literal(raw: str) -> Any:
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw  # a bare word: a string


def _set(doc: dict, dotted: list[str], value: Any, item: str) -> None:
    node = doc
    for seg in dotted[:-1]:
        nxt = node.setdefault(seg, {})
        if not isinstance(nxt, dict):
            raise ConfigError(item, f"{seg} is not a table")
        node = nxt
    node[dotted[-1]] = value


_CUSTOM_PREFIXES = ("model.", "bench.friction", "controller.feedforward.model.")


def split_custom(data: Mapping[str, Any], overrides: list[str]):
    """Take the parts of a document the declarative schema does not describe.

    Parameters
    ----------
    data : mapping
        The parsed document.
    overrides : list of str
        ``dotted.key=value`` items.

    Returns
    -------
    (dict, dict, list of str)
        The document without them (for the schema), the parts (``model``, the raw
        ``bench`` keys, ``friction``, the feedforward's nominal ``ffw_model``; ``None``
        without a ``[model]`` section) and the remaining overrides.
    """
    doc = copy.deepcopy(dict(data))
    model_over = [o for o in overrides if o.split("=", 1)[0].strip().startswith("model.")]
    if "model" not in doc and not model_over:
        return doc, {"model": None}, overrides
    rest = []
    section = doc.pop("model", {})
    if not isinstance(section, dict):
        raise ConfigError("model", f"must be a table, got {section!r}")
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if sep and key.startswith(_CUSTOM_PREFIXES):
            target = section if key.startswith("model.") else doc
            path = key.split(".")[1:] if key.startswith("model.") else key.split(".")
            _set(target, path, _literal(raw.strip()), item)
        else:
            rest.append(item)
    bench = doc.setdefault("bench", {})
    if not isinstance(bench, dict):
        raise ConfigError("bench", f"must be a table, got {bench!r}")
    if bench.get("preset", "custom") != "custom":
        raise ConfigError(
            "bench.preset", f"must be 'custom' with a [model] section, got {bench['preset']!r}"
        )
    bench["preset"] = "custom"
    given = copy.deepcopy(bench)
    friction = bench.pop("friction", [])
    _refuse_torsional_keys(bench)
    ffw = (doc.get("controller") or {}).get("feedforward")
    ffw_model = ffw.pop("model", None) if isinstance(ffw, dict) else None
    parts = {"model": section, "bench": given, "friction": friction, "ffw_model": ffw_model}
    return doc, parts, rest


def resolve_custom(cfg: dict[str, Any], data: Mapping[str, Any], parts: Mapping[str, Any]) -> None:
    """Put the checked custom parts into a validated config (in place).

    Parameters
    ----------
    cfg : dict
        The config as validated by the schema.
    data : mapping
        The document the schema saw.
    parts : mapping
        From :func:`split_custom`.

    Raises
    ------
    ConfigError
        If ``bench.preset = "custom"`` has no ``[model]``, or a custom part is invalid.
    """
    if parts.get("model") is None:
        cfg["model"] = None
        if cfg["bench"]["preset"] == "custom":
            raise ConfigError("bench.preset", "'custom' needs a [model] section")
        del cfg["bench"]["sensor_coordinate"]
        return
    section = check_model_section(parts["model"])
    model = build_model(section)
    raw = dict(parts["bench"])
    raw["friction"] = parts["friction"]
    extra = check_custom_bench(raw, model)
    b = cfg["bench"]
    for k in _TORSIONAL_ONLY:
        b.pop(k, None)
    b.update(extra)
    cfg["model"] = section
    ffw = cfg["controller"]["feedforward"]
    if ffw is not None:
        _, fn = _factory(section)
        ffw["model"] = _check_params(fn, parts["ffw_model"], "controller.feedforward.model")
        nominal_model(cfg)  # builds, or names the field


def apply_experiment_overrides(doc: Mapping[str, Any], overrides: list[str]) -> dict[str, Any]:
    """``dotted.key=value`` overrides on an experiment document, custom parts included.

    Like :func:`servofunnel.config.schema.apply_overrides` with the experiment schema, and
    also for the paths the schema does not describe (``model.*``, ``bench.friction``,
    ``controller.feedforward.model.*`` of a custom model), which are set as given and
    checked when the document is loaded (:func:`~servofunnel.experiments.build.
    load_experiment`). Studies use it to sweep a custom model's parameters.

    Parameters
    ----------
    doc : mapping
        An experiment document (parsed TOML or a resolved config).
    overrides : list of str
        ``dotted.key=value`` items (values in TOML syntax).

    Returns
    -------
    dict
        A new document.

    Raises
    ------
    ConfigError
        For an override of a path the schema does not know (outside the custom parts).
    """
    from servofunnel.config.schema import apply_overrides
    from servofunnel.experiments.schema import EXPERIMENT

    custom, rest = [], []
    for item in overrides:
        key = item.partition("=")[0].strip()
        (custom if key.startswith(_CUSTOM_PREFIXES) else rest).append(item)
    out = copy.deepcopy(dict(apply_overrides(dict(doc), rest, EXPERIMENT)))
    for item in custom:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(item, "override must have the form dotted.key=value")
        _set(out, key.strip().split("."), _literal(raw.strip()), item)
    return out
