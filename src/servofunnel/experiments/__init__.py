"""Experiments: TOML configs, their validation, and building a run from them.

:mod:`servofunnel.experiments.config` is the generic, declarative schema framework
(:class:`Field`, :class:`Section`, :class:`Variant`, :func:`validate`, overrides, TOML
writing, Markdown reference). The concrete experiment schema is built on top of it.
"""

from .config import (
    REQUIRED,
    ConfigError,
    Field,
    ListOf,
    Section,
    Variant,
    apply_overrides,
    describe,
    dump_toml,
    load_config,
    load_toml,
    validate,
)

__all__ = [
    "REQUIRED",
    "ConfigError",
    "Field",
    "ListOf",
    "Section",
    "Variant",
    "apply_overrides",
    "describe",
    "dump_toml",
    "load_config",
    "load_toml",
    "validate",
]
