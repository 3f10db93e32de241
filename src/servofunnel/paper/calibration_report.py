"""What a calibration study found: regions, conflicts, the best bench, the mechanism.

:func:`analyse` reduces a :class:`~servofunnel.paper.calibration.CalibrationResult` to
plain numbers (no plotting); :func:`write_report` writes them as ``calibration.json`` and
``calibration.md`` with three figures under ``out/figures/``:

* ``marginals.png``: for each axis, the fraction of screened benches on which each finding
  holds, per quarter of the axis' range (one-dimensional marginals);
* ``maps.png``: for the findings that hold least often, the two axes whose joint
  quarters change the holding rate most (the most informative two-dimensional maps);
* ``conflicts.png``: the lift ``P(A and B) / (P(A) P(B))`` of every pair of findings over
  the screened benches; a lift far below 1 means the two rarely hold together.

A finding *holds* on a screened bench if it holds robustly over the seeds the screen ran
(:func:`.findings.robust`: 4 of 5 with the shipped study's 5 seeds; with 1 seed, on that
seed), so the rates, marginals, maps and conflicts describe robust holding; the parts of
the compound findings are rates over every screened bench-seed.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.paper.calibration_space import FINDING_IDS, TIMING_TARGETS
from servofunnel.paper.findings import FB6_RUNS, FINDINGS
from servofunnel.sim.files import atomic_write_text, write_json_atomic

__all__ = ["MECHANISM", "N_BINS", "analyse", "bench_record", "write_report"]

N_BINS = 4
"""Bins per axis of the marginals and maps (quarters of the unit-cube coordinate)."""
MECHANISM = "F4 timed + F5 + F2"
"""Issue 18's target: P_fb6 leaves at 1 kHz within 40 % of 5 s and at 2 kHz within 40 % of
10 s (F4 with the paper's times), the combined controller holds at both rates (F5), and
P_ffw5 is the best feedforward tuning (F2)."""
TIMING_TOLERANCE = 0.4
"""Relative tolerance of "about 5 s" and "about 10 s" in :data:`MECHANISM`."""
_MIN_CELL = 5


def _statements() -> dict[str, str]:
    out = {}
    for i, fn in enumerate(FINDINGS):
        doc = (fn.__doc__ or "").strip().split("\n\n")[0]
        text = " ".join(doc.split(":", 1)[-1].split()).replace("``", "")
        out[f"F{i + 1}"] = text[:1].upper() + text[1:]
    return out


def _timed(rec: Mapping[str, Any]) -> bool:
    t1, t2 = (rec["t_exit"].get(n) for n in FB6_RUNS)
    ok = [
        t is not None and abs(t - target) <= TIMING_TOLERANCE * target
        for t, target in zip((t1, t2), TIMING_TARGETS, strict=True)
    ]
    return all(ok) and t1 < t2


def _mechanism(rec: Mapping[str, Any]) -> bool:
    h = rec["holds"]
    return bool(_timed(rec) and h.get("F4") and h.get("F5") and h.get("F2"))


def _coords(res: Any, points: Sequence[Mapping[str, Any]]) -> np.ndarray:
    axes = res.study.space.axes
    return np.array([[a.coordinate(p[a.key]) for a in axes] for p in points]).reshape(
        len(points), len(axes)
    )


def _bins(x: np.ndarray) -> np.ndarray:
    return np.minimum((x * N_BINS).astype(int), N_BINS - 1)


def _parts(recs: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Sub-criteria of the findings that need several conditions, from the stored metrics.

    The same conditions as :mod:`.findings` (F9 a-c, F11 ordering, F14 a-b), evaluated on
    the runs' metrics of each screened bench, so the report can say which part fails.
    """
    from servofunnel.paper.findings import (
        COMBINED_RUNS,
        COMPARABLE_FACTOR,
        FB_RUNS,
        FFW_RUNS,
        WIDE_FACTOR,
    )

    def g(m: Mapping[str, Any], n: str, k: str) -> float:
        v = m[n][k]
        return math.inf if v is None or not math.isfinite(v) else float(v)

    cnt: dict[str, int] = {}

    def add(key: str, ok: bool) -> None:
        cnt[key] = cnt.get(key, 0) + int(ok)

    ffw = FFW_RUNS[1:]
    for r in recs:
        m = r["metrics"]
        if not m:
            continue
        u_fb = max(g(m, n, "u_sum_t") for n in FB_RUNS)
        e_fb = min(g(m, n, "e_sum_t") for n in FB_RUNS)
        add(
            "F9 (a) feedforward energy above every feedback-only run",
            min(g(m, n, "u_sum_t") for n in ffw) > u_fb,
        )
        med = float(np.median([g(m, n, "e_sum_t") for n in ffw]))
        others = [g(m, n, "e_sum_t") for n in FB_RUNS + COMBINED_RUNS]
        add(
            "F9 (b) feedforward errors medium (inside the feedback/combined range)",
            min(others) < med < max(others),
        )
        add(
            "F9 (c) combined: more energy, comparable errors",
            all(
                g(m, n, "u_sum_t") > u_fb and g(m, n, "e_sum_t") <= COMPARABLE_FACTOR * e_fb
                for n in COMBINED_RUNS
            ),
        )
        add(
            "F11 P_fb1 (c = 0.3) below every c = 0.5 run",
            g(m, FB_RUNS[0], "e_sum_t") < min(g(m, n, "e_sum_t") for n in FB_RUNS[1:]),
        )
        add(
            "F14 (a) every feedforward stationary error above the combined runs'",
            min(g(m, n, "e_sum_s") for n in FFW_RUNS)
            > max(g(m, n, "e_sum_s") for n in COMBINED_RUNS),
        )
        add(
            "F14 (b) feedback-only input variance above the combined runs'",
            min(g(m, n, "sigma2_u_s") for n in FB_RUNS)
            > max(g(m, n, "sigma2_u_s") for n in COMBINED_RUNS),
        )
        es = [g(m, n, "e_sum_s") for n in FB_RUNS]
        add(
            f"F14 (b) feedback-only stationary errors span a factor >= {WIDE_FACTOR:g}",
            min(es) > 0 and max(es) / min(es) >= WIDE_FACTOR,
        )
    n = max(1, len(recs))
    return {k: v / n for k, v in cnt.items()}


def analyse(res: Any) -> dict[str, Any]:
    """The study's findings as plain numbers (see the module docstring).

    Parameters
    ----------
    res : CalibrationResult
        From :func:`.calibration.run_calibration`.

    Returns
    -------
    dict
        ``screen`` (counts and per-finding rates), ``marginals`` (axis -> finding -> rate
        per bin), ``maps`` (finding -> the most informative axis pair and its rate grid),
        ``conflicts`` (pairs with their lift), ``mechanism`` (issue 18: rate per drive and
        current-loop class), ``best`` (the best confirmed bench), ``all_hold`` (whether a
        bench holds every finding robustly).
    """
    st = res.study
    axes = st.space.axes
    from servofunnel.paper.findings import robust

    screened = [
        e
        for e in res.benches
        if e.stage == "screen" and e.seeds and not any(r.get("error") for r in e.seeds.values())
    ]
    errors = [e for e in res.benches if any(r.get("error") for r in e.seeds.values())]
    seeds_of = [[e.seeds[s] for s in sorted(e.seeds)] for e in screened]
    recs = [r for rs in seeds_of for r in rs]  # every screened bench-seed
    n = len(screened)

    def held(ok: Any) -> list[bool]:  # robustly over each screened bench's seeds
        return [robust(sum(bool(ok(r)) for r in rs), len(rs)) for rs in seeds_of]

    H = np.array(
        [held(lambda r, f=f: r["holds"].get(f)) for f in FINDING_IDS], dtype=bool
    ).reshape(len(FINDING_IDS), n).T
    mech = np.array(held(_mechanism), dtype=bool)
    timed = np.array(held(_timed), dtype=bool)
    X = _coords(res, [e.point for e in screened]) if n else np.zeros((0, len(axes)))
    B = _bins(X) if n else X.astype(int)
    cols = {f: H[:, i] for i, f in enumerate(FINDING_IDS)}
    cols[MECHANISM] = mech
    rates = {f: float(np.mean(v)) if n else math.nan for f, v in cols.items()}

    marginals: dict[str, dict[str, list[float | None]]] = {}
    for j, a in enumerate(axes):
        nb = len(a.choices) if a.discrete else N_BINS
        idx = (
            np.array([a.choices.index(e.point[a.key]) for e in screened], dtype=int)
            if a.discrete
            else B[:, j]
        )
        marginals[a.key] = {
            f: [
                float(np.mean(v[idx == b])) if np.count_nonzero(idx == b) else None
                for b in range(nb)
            ]
            for f, v in cols.items()
        }

    maps: dict[str, Any] = {}
    hard = [f for f in cols if 0 < rates[f] < 0.9]
    hard = sorted(hard, key=lambda f: rates[f])[:4]
    for f in hard:
        v = cols[f]
        best_pair, best_spread, best_grid = None, -1.0, None
        for j, k in itertools.combinations(range(len(axes)), 2):
            if axes[j].discrete or axes[k].discrete:
                continue
            grid = np.full((N_BINS, N_BINS), np.nan)
            for bj in range(N_BINS):
                for bk in range(N_BINS):
                    m = (B[:, j] == bj) & (B[:, k] == bk)
                    if np.count_nonzero(m) >= _MIN_CELL:
                        grid[bj, bk] = np.mean(v[m])
            if np.all(np.isnan(grid)):
                continue
            spread = float(np.nanmax(grid) - np.nanmin(grid))
            if spread > best_spread:
                best_pair, best_spread, best_grid = (axes[j].key, axes[k].key), spread, grid
        if best_pair is not None:
            maps[f] = {
                "axes": list(best_pair),
                "spread": best_spread,
                "grid": [[None if math.isnan(x) else float(x) for x in row] for row in best_grid],
            }

    conflicts = []
    for (i, a), (j, b) in itertools.combinations(enumerate(FINDING_IDS), 2):
        pa, pb = float(np.mean(H[:, i])) if n else 0.0, float(np.mean(H[:, j])) if n else 0.0
        both = int(np.count_nonzero(H[:, i] & H[:, j]))
        lift = both / n / (pa * pb) if n and pa > 0 and pb > 0 else math.nan
        conflicts.append({"a": a, "b": b, "p_a": pa, "p_b": pb, "both": both, "lift": lift})
    conflicts.sort(key=lambda c: math.inf if math.isnan(c["lift"]) else c["lift"])

    mech_by: dict[str, Any] = {}
    for key in ("drive",):
        ax = next((a for a in axes if a.key == key), None)
        if ax is None:
            continue
        for c in ax.choices:
            m = np.array([e.point[key] == c for e in screened], dtype=bool)
            if np.any(m):
                mech_by[f"{key}={c}"] = {
                    "benches": int(np.count_nonzero(m)),
                    "F4": float(np.mean(cols["F4"][m])),
                    "F4 timed": float(np.mean(timed[m])),
                    "F5": float(np.mean(cols["F5"][m])),
                    "F4 timed + F5": float(np.mean(timed[m] & cols["F5"][m])),
                    "F2": float(np.mean(cols["F2"][m])),
                    MECHANISM: float(np.mean(mech[m])),
                }
    best = res.best
    confirmed = []
    for e in res.confirmed[:10]:
        rob = e.robust()
        confirmed.append(
            {
                "id": e.id,
                "stage": e.stage,
                "robust": [f for f in FINDING_IDS if rob[f]],
                "n_robust": sum(rob.values()),
                "score": e.score,
                "seeds": len(e.seeds),
                "mechanism_seeds": sum(_mechanism(r) for r in e.seeds.values()),
            }
        )
    out: dict[str, Any] = {
        "study": {"name": st.name, "path": st.path, "seed": st.seed, "seeds": st.seeds},
        "screen": {
            "benches": n,
            "seeds": sorted({len(rs) for rs in seeds_of}),
            "errors": len(errors),
            "rates": rates,
        },
        "evaluated": {
            "benches": len(res.benches),
            "bench_seeds": sum(len(e.seeds) for e in res.benches),
            "seconds": res.seconds,
        },
        "marginals": marginals,
        "maps": maps,
        "conflicts": conflicts,
        "mechanism": mech_by,
        "parts": _parts(recs),
        "confirmed": confirmed,
        "best": None,
        "all_hold": False,
    }
    if best is not None:
        rob = best.robust()
        out["best"] = {
            "id": best.id,
            "stage": best.stage,
            "values": best.values,
            "point": best.point,
            "robust": {f: rob[f] for f in FINDING_IDS},
            "n_holds": {f: best.n_holds(f) for f in FINDING_IDS},
            "seeds": sorted(best.seeds),
            "t_exit": {str(s): r["t_exit"] for s, r in sorted(best.seeds.items())},
            "score": best.score,
        }
        out["all_hold"] = all(rob.values())
    return out


# -- writing --------------------------------------------------------------------------------


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return "nan" if math.isnan(x) else f"{x:.3g}"
    return str(x)


def _figures(a: Mapping[str, Any], fig_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from servofunnel.sim.files import atomic_write_bytes

    def save(fig: Any, name: str) -> str:
        import io

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90)
        plt.close(fig)
        atomic_write_bytes(fig_dir / name, buf.getvalue())
        return name

    fig_dir.mkdir(parents=True, exist_ok=True)
    names = []
    marg = a["marginals"]
    keys = list(marg)
    shown = [f for f in FINDING_IDS if 0 < a["screen"]["rates"][f] < 1] + [MECHANISM]
    ncol = 5
    nrow = max(1, math.ceil(len(keys) / ncol))
    fig, axs = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.4 * nrow), squeeze=False)
    for ax, key in zip(axs.flat, keys, strict=False):
        for f in shown:
            ys = [np.nan if v is None else v for v in marg[key][f]]
            ax.plot(
                range(len(ys)),
                ys,
                marker="o",
                lw=1.2 if f != MECHANISM else 2.5,
                color="k" if f == MECHANISM else None,
                label=f,
            )
        ax.set_title(key, fontsize=9)
        ax.set_ylim(-0.02, 1.02)
        ax.tick_params(labelsize=7)
    for ax in list(axs.flat)[len(keys) :]:
        ax.axis("off")
    axs.flat[0].legend(fontsize=6, ncol=2)
    fig.suptitle(
        "fraction of screened benches on which each finding holds, per quarter of "
        "each axis (discrete axes: per choice)",
        fontsize=10,
    )
    fig.tight_layout()
    names.append(save(fig, "marginals.png"))

    maps = a["maps"]
    if maps:
        fig, axs = plt.subplots(1, len(maps), figsize=(4.0 * len(maps), 3.6), squeeze=False)
        for ax, (f, m) in zip(axs.flat, maps.items(), strict=True):
            g = np.array([[np.nan if v is None else v for v in row] for row in m["grid"]])
            im = ax.imshow(g, origin="lower", vmin=0, vmax=1, cmap="viridis")
            ax.set_xlabel(f"{m['axes'][1]} (quarter)")
            ax.set_ylabel(f"{m['axes'][0]} (quarter)")
            ax.set_title(f"{f}: rate {a['screen']['rates'][f]:.2f}", fontsize=9)
            fig.colorbar(im, ax=ax, shrink=0.8)
        fig.tight_layout()
        names.append(save(fig, "maps.png"))

    ids = list(FINDING_IDS)
    L = np.full((len(ids), len(ids)), np.nan)
    for c in a["conflicts"]:
        i, j = ids.index(c["a"]), ids.index(c["b"])
        L[i, j] = L[j, i] = c["lift"]
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    im = ax.imshow(np.log2(np.clip(L, 0.25, 4.0)), cmap="RdBu", vmin=-2, vmax=2)
    ax.set_xticks(range(len(ids)), ids, fontsize=7)
    ax.set_yticks(range(len(ids)), ids, fontsize=7)
    fig.colorbar(im, ax=ax, label="log2 lift (< 0: rarely hold together)")
    ax.set_title("co-occurrence of findings over the screened benches", fontsize=9)
    fig.tight_layout()
    names.append(save(fig, "conflicts.png"))
    return names


def _seeds(screen: Mapping[str, Any]) -> str:
    return "/".join(str(k) for k in screen.get("seeds", [1])) or "0"


def _markdown(a: Mapping[str, Any], figures: Sequence[str]) -> str:
    st = _statements()
    s = a["screen"]
    lines = [
        f"# Calibration study `{a['study']['path']}`",
        "",
        f"Screened {s['benches']} benches ({_seeds(s)} noise seeds each; {s['errors']} "
        f"rejected by the twin); {a['evaluated']['benches']} benches and "
        f"{a['evaluated']['bench_seeds']} bench-seeds evaluated in all. Wall time of this call: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in a["evaluated"]["seconds"].items())
        + " (0 s: everything was stored).",
        "",
        f"## Where each finding holds robustly (screen, {_seeds(s)} seeds)",
        "",
        "| finding | holds on | statement |",
        "|---|---|---|",
    ]
    for f in (*FINDING_IDS, MECHANISM):
        lines.append(f"| {f} | {100 * s['rates'][f]:.1f} % | {st.get(f, 'issue 18 target')} |")
    lines += ["", *(f"![{n}](figures/{n})" for n in figures), ""]
    lines += ["## Most informative two-dimensional maps", ""]
    for f, m in a["maps"].items():
        lines.append(
            f"- {f}: {m['axes'][0]} x {m['axes'][1]} (holding rate varies by {m['spread']:.2f} "
            "across their quarters)"
        )
    lines += ["", "## Conflicts (pairs that rarely hold together)", ""]
    lines += ["| A | B | P(A) | P(B) | benches with both | lift |", "|---|---|---|---|---|---|"]
    for c in [c for c in a["conflicts"] if not math.isnan(c["lift"])][:10]:
        lines.append(
            f"| {c['a']} | {c['b']} | {c['p_a']:.3f} | {c['p_b']:.3f} | {c['both']} | "
            f"{c['lift']:.2f} |"
        )
    lines += ["", "## Parts of the compound findings (every screened bench-seed)", ""]
    lines += ["| condition | holds on |", "|---|---|"]
    lines += [f"| {k} | {100 * v:.1f} % |" for k, v in a.get("parts", {}).items()]
    lines += ["", f"## Issue 18: which mechanism gives {MECHANISM}", ""]
    if a["mechanism"]:
        cols = ["benches", "F4", "F4 timed", "F5", "F4 timed + F5", "F2", MECHANISM]
        lines += ["| drive | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
        for k, v in a["mechanism"].items():
            lines.append(f"| {k} | " + " | ".join(_fmt(v[c]) for c in cols) + " |")
    lines += ["", "## Confirmed benches (all seeds), best first", ""]
    lines += ["| id | stage | robust findings | score | seeds with the issue-18 target |"]
    lines += ["|---|---|---|---|---|"]
    for c in a["confirmed"]:
        lines.append(
            f"| {c['id']} | {c['stage']} | {c['n_robust']}: {', '.join(c['robust'])} | "
            f"{c['score']:.2f} | {c['mechanism_seeds']}/{c['seeds']} |"
        )
    b = a["best"]
    if b is not None:
        lines += ["", f"## Best bench `{b['id']}` ({b['stage']})", ""]
        lines += ["| finding | seeds holding | robust |", "|---|---|---|"]
        for f in FINDING_IDS:
            yes = "yes" if b["robust"][f] else "no"
            lines.append(f"| {f} | {b['n_holds'][f]}/{len(b['seeds'])} | {yes} |")
        lines += ["", "| value | |", "|---|---|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in sorted(b["values"].items())]
        lines.append("")
        lines.append(
            "Every finding holds robustly on this bench."
            if a["all_hold"]
            else "Not every finding holds robustly on this bench: see the conflicts above."
        )
    return "\n".join(lines) + "\n"


def bench_record(a: Mapping[str, Any]) -> dict[str, Any]:
    """The best bench of an analysis as the record ``servofunnel reproduce`` runs.

    Parameters
    ----------
    a : mapping
        From :func:`analyse` (with a best bench).

    Returns
    -------
    dict
        ``label`` (``"calibrated"`` if every finding holds robustly, else ``"closest"``),
        ``study``, ``seed``, ``id``, ``values`` (``torsional_bench`` keywords), ``source``
        (the text each value's source reads), ``robust`` (finding id -> bool in the study),
        ``t_exit`` (per seed).

    Raises
    ------
    ValueError
        If the analysis has no best bench.
    """
    b = a.get("best")
    if not b:
        raise ValueError("analysis: no confirmed bench to ship")
    st = a["study"]
    return {
        "label": "calibrated" if a["all_hold"] else "closest",
        "study": st["path"],
        "seed": st["seed"],
        "id": b["id"],
        "values": b["values"],
        "source": f"calibrated to the paper's findings by study {Path(st['path']).name}, "
        f"seed {st['seed']}",
        "robust": b["robust"],
        "n_holds": b["n_holds"],
        "seeds": b["seeds"],
        "t_exit": b["t_exit"],
    }


def write_report(res: Any, out: str | os.PathLike[str]) -> str:
    """Write ``calibration.json``, ``calibration.md`` and the figures under ``out``.

    Parameters
    ----------
    res : CalibrationResult
        From :func:`.calibration.run_calibration`.
    out : str or path
        The study's output directory.

    Returns
    -------
    str
        The path of ``calibration.md``.
    """
    outp = Path(out)
    a = analyse(res)
    write_json_atomic(a, outp / "calibration.json")
    if a["best"] is not None:
        write_json_atomic(bench_record(a), outp / "best_bench.json")
    figs = _figures(a, outp / "figures") if a["screen"]["benches"] else []
    path = outp / "calibration.md"
    atomic_write_text(path, _markdown(a, figs))
    return str(path)
