"""The files of an identification: ``bench.toml``, ``run.json``, ``figure.png``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.ident.data import Record
from servofunnel.sim.bench.presets import TORSIONAL_DEFAULTS
from servofunnel.sim.files import atomic_write_text, atomic_writer, mark_complete, write_json_atomic
from servofunnel.sim.results import collect_versions

__all__ = ["bench_toml", "write_identification"]

# keys the experiment schema's [bench] accepts, in its order
_BENCH_KEYS = tuple(TORSIONAL_DEFAULTS)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return repr(float(v))
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


def bench_toml(result: Any) -> str:
    """The identified bench as a ``[bench]`` table for an experiment file.

    Every key is written (fitted values with their standard error as a comment); ``Fs``
    only when it does not follow ``Fc``, ``lag = 0`` for no lag.

    Parameters
    ----------
    result : Identification
        From :func:`~servofunnel.ident.identify.identify`.
    """
    from servofunnel.ident.params import CONTINUOUS

    fitted = {CONTINUOUS.get(k, k): k for k in result.estimates}
    lines = [
        "# identified by servofunnel identify from "
        + ", ".join(r["name"] for r in result.info["fitted_to"]),
        f"# status: {result.status}" + ("".join(f"\n#   {f}" for f in result.flags)),
        "[bench]",
        'preset = "torsional"',
    ]
    for key in _BENCH_KEYS:
        v = result.bench.get(key)
        if key == "Fs" and v is None:
            continue
        if key == "lag" and v is None:
            v = 0.0
        line = f"{key} = {_toml_value(v)}"
        if key in fitted:
            name = fitted[key]
            se = result.std_error.get(name)
            line += "  # fitted" + (f", std error {se:.3g}" if se is not None else "")
        lines.append(line)
    return "\n".join(lines) + "\n"


def _figure(records: list[Record], sims: dict[str, np.ndarray], path: Path, fitted: set[str]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(records)
    fig, axes = plt.subplots(2, n, figsize=(6.5 * n, 5.5), squeeze=False, sharex="col")
    for j, r in enumerate(records):
        ys = sims[r.name]
        a, b = axes[0, j], axes[1, j]
        a.plot(r.t, r.y, lw=0.6, label="measured")
        a.plot(r.t, ys, lw=0.6, label="twin (exact, identified)")
        a.set_title(f"{r.name} ({'fit' if r.name in fitted else 'validation'})")
        a.set_ylabel("y")
        a.legend(loc="upper right", fontsize=8)
        b.plot(r.t, r.y - ys, lw=0.5, color="C3")
        b.set_ylabel("residual")
        b.set_xlabel("t / s")
    fig.tight_layout()
    with atomic_writer(path) as fh:
        fig.savefig(fh, dpi=100, format="png")
    plt.close(fig)


def write_identification(
    result: Any,
    records: list[Record],
    sims: dict[str, np.ndarray],
    out: str | Path,
    *,
    figure: bool = True,
) -> Path:
    """Write ``bench.toml``, ``run.json`` and ``figure.png`` atomically, then ``_COMPLETE``.

    Parameters
    ----------
    result : Identification
        The result.
    records : list of Record
        Fitting and validation records (for the figure).
    sims : dict
        Record name -> the exact twin's simulated output.
    out : str or pathlib.Path
        The directory (created).
    figure : bool
        Draw ``figure.png``.
    """
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_text(d / "bench.toml", bench_toml(result))
    info = dict(result.info)
    info["versions"] = collect_versions()
    write_json_atomic(info, d / "run.json")
    files = ["bench.toml", "run.json"]
    if figure:
        fitted = {r["name"] for r in result.info["fitted_to"]}
        _figure(records, sims, d / "figure.png", fitted)
        files.append("figure.png")
    mark_complete(d, files)
    return d
