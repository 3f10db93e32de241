"""Layer 3, config: the generic declarative schema framework for TOML files.

:mod:`~servofunnel.config.schema` defines fields, sections and variants, validates a
document against them with one-line errors naming the field and the accepted values,
applies ``--set`` overrides, writes TOML and renders a Markdown reference. The experiment
files (:mod:`servofunnel.experiments`) and the study files (:mod:`servofunnel.studies`) are
built on it.

May import: the standard library and :mod:`servofunnel.errors` only.
"""
