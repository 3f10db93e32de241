"""Text outputs of ``servofunnel reproduce``: ``comparison.md``, ``report.html``, the summary.

Pure formatting: every number and verdict comes from the runs (:mod:`.findings`,
:class:`.reproduce.ReproduceSummary`); the only fixed text is headings, the paper's
statements (carried by the findings and the table cells) and the description of the
criteria. ``report.html`` is one self-contained page: figures are embedded as base64 PNG,
there are no external resources, and a small inline script sets ``data-images-ok="true"``
on ``<body>`` once every image has decoded (``naturalWidth > 0``), so a headless browser
can check that the figures render.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from servofunnel.paper.findings import PAPER_RUNS, TABLE_COLUMNS, TABLE_RATES, Cell, Finding
from servofunnel.sim.metrics import PAPER_METRICS

if TYPE_CHECKING:  # pragma: no cover
    from servofunnel.paper.summary import ReproduceSummary, RunRow

__all__ = ["comparison_markdown", "render_report", "summary_text"]

_FIGURE_CAPTIONS: dict[str, str] = {
    "group_feedforward": "Feedforward only, online at 1 kHz (P_ffw1 ... P_ffw5): input, output, "
    "error.",
    "group_feedback": "Feedback only at 2 kHz (P_fb1 ... P_fb5): input, output, error with funnel.",
    "group_feedback_P6": "Feedback only with P_fb6 at 1 kHz and 2 kHz.",
    "group_combined": "Combined P_fb6 + P_ffw5 at 1 kHz (online) and 2 kHz (lookup table).",
    "compare_1kHz": "At 1 kHz: feedforward only (P_ffw5), feedback only (P_fb6), combined.",
    "funnel_overview": "Funnel radius psi(t) of the funnel parameter sets.",
    "performance_transient": "Transient regime: e_sum_t over u_sum_t, one marker per run.",
    "performance_stationary": "Stationary regime: e_sum_s over sigma2_s(u), one marker per run.",
    "sensitivity": "Sensitivity: which finding holds with one bench value changed at a time.",
    "group_sampled": "Beyond the paper: sampled-data funnel (Lanza et al.), P_fb6 funnel.",
    "group_higher_order": "Beyond the paper: angle output, relative degree two (Berger et al.).",
    "group_learning": "Beyond the paper: feedforward parameters learned during the run.",
}


def _num(x: float | None) -> str:
    if x is None:
        return ""
    return "nan" if not math.isfinite(x) else f"{x:.4g}"


def _md(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _cell_map(cells: Sequence[Cell]) -> dict[tuple[str, str], Cell]:
    return {(c.rate, c.column): c for c in cells}


def comparison_markdown(
    cells: Sequence[Cell], findings: Sequence[Finding], rows: Sequence[RunRow] = ()
) -> str:
    """The paper's qualitative table rebuilt from the runs, and the findings with verdicts.

    Parameters
    ----------
    cells : sequence of Cell
        From :func:`.findings.compare_table`.
    findings : sequence of Finding
        From :func:`.findings.evaluate_findings`.
    rows : sequence of RunRow, optional
        The runs (status and exit time listed at the end).

    Returns
    -------
    str
        Markdown text.
    """
    cm = _cell_map(cells)
    out = [
        "# The paper's comparison, rebuilt from the simulated runs",
        "",
        "Each cell: what the paper reports (**paper**), what happened in the runs of that cell "
        "(**runs**), and whether they agree (**verdict**, with the criterion).",
        "",
        "| rate | " + " | ".join(TABLE_COLUMNS) + " |",
        "|---|" + "---|" * len(TABLE_COLUMNS),
    ]
    for rate in TABLE_RATES:
        parts = []
        for col in TABLE_COLUMNS:
            c = cm.get((rate, col))
            if c is None:
                parts.append("(not evaluated)")
                continue
            parts.append(
                _md(
                    f"**paper:** {c.paper}<br>**runs:** {c.observed}<br>"
                    f"**verdict:** {c.agreement} ({c.basis})"
                )
            )
        out.append(f"| {rate} | " + " | ".join(parts) + " |")
    out += [
        "",
        "## The paper's findings",
        "",
        "| id | the paper | verdict on the simulated bench | evidence |",
        "|---|---|---|---|",
    ]
    for f in findings:
        out.append(f"| {f.id} | {_md(f.statement)} | **{f.verdict}** | {_md(f.evidence)} |")
    if rows:
        out += [
            "",
            "## Runs",
            "",
            "| run | status | left the funnel at [s] | e_sum_s | sigma2_u_s |",
            "|---|---|---|---|---|",
        ]
        for r in rows:
            out.append(
                f"| {r.name} | {r.status} | {_num(r.t_left_funnel)} | "
                f"{_num(r.metrics['e_sum_s'])} | {_num(r.metrics['sigma2_u_s'])} |"
            )
    return "\n".join(out) + "\n"


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{data}">'


_STYLE = """
body{font-family:system-ui,sans-serif;max-width:1180px;margin:1.5em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.8em 0;font-size:0.86em}
th,td{border:1px solid #bbb;padding:0.3em 0.5em;vertical-align:top;text-align:left}
th{background:#eee} td.ok{background:#d9ead3} td.bad{background:#f4cccc} td.na{background:#eee}
figure{margin:1em 0} figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:0.9em;color:#444} code{background:#f4f4f4;padding:0 0.2em}
"""

_SCRIPT = """
(function(){
  function check(){
    var imgs=Array.prototype.slice.call(document.images);
    var ok=imgs.length>0&&imgs.every(function(i){return i.complete&&i.naturalWidth>0;});
    document.body.setAttribute('data-images',String(imgs.length));
    document.body.setAttribute('data-images-ok',ok?'true':'false');
  }
  window.addEventListener('load',check);
})();
"""


def _verdict_class(ok: bool | None) -> str:
    return "na" if ok is None else ("ok" if ok else "bad")


def _fails(summary: ReproduceSummary, finding_id: str) -> list[tuple[str, Any]]:
    s = summary.sensitivity
    held = set(s.holds_at(finding_id)) if s else set()
    return [(p, v) for p, v, _ in (s.rows if s else []) if (p, v) not in held]


def render_report(
    summary: ReproduceSummary,
    figures: Mapping[str, Path],
    bench: Mapping[str, Mapping[str, Any]],
    other_bench: Sequence[str] = (),
) -> str:
    """The HTML report: findings, table, runs, figures, bench values, sensitivity.

    Parameters
    ----------
    summary : ReproduceSummary
        What :func:`.reproduce.reproduce` computed.
    figures : mapping of str to Path
        Figure key -> PNG file (embedded as base64).
    bench : mapping
        ``{name: {"value", "unit", "source"}}`` of the bench the paper's runs used.
    other_bench : sequence of str
        Runs whose bench differs from ``bench`` (their files set other values).

    Returns
    -------
    str
        A complete HTML document with no external resources.
    """
    from servofunnel.paper.sensitivity import SENSITIVITY_RATIONALE

    h: list[str] = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>servofunnel: the paper reproduced on the simulated bench</title>",
        f"<style>{_STYLE}</style></head>",
        "<body>",
        "<h1>Funnel control with servo-constraint feedforward: the paper's experiments on "
        "the simulated torsional bench</h1>",
    ]
    n_sims = len(summary.runs) + (summary.sensitivity.n_runs if summary.sensitivity else 0)
    h.append(
        f"<p>{len(summary.runs)} runs (wall time {summary.wall_main:.1f} s with run files and "
        f"per-run figures, {summary.jobs} worker process(es)); {n_sims} simulations in all; "
        f"total {summary.wall_total:.1f} s.</p>"
    )

    if summary.findings:
        held = sum(f.holds for f in summary.findings)
        h.append(
            f"<h2>Findings of the paper</h2><p>{held} of {len(summary.findings)} findings hold "
            "on the simulated bench with its documented default values.</p>"
        )
        h.append(
            "<table><tr><th>id</th><th>the paper</th><th>verdict</th><th>evidence</th>"
            + ("<th>holds at (sensitivity)</th>" if summary.sensitivity else "")
            + "</tr>"
        )
        for f in summary.findings:
            extra = ""
            if summary.sensitivity:
                at = summary.sensitivity.holds_at(f.id)
                total = len(summary.sensitivity.rows)
                extra = (
                    f"<td>holds in {len(at)} of {total} settings"
                    + (
                        "; fails at: "
                        + _e(", ".join(f"{p} = {v:g}" for p, v in _fails(summary, f.id)))
                        if 2 * len(at) > total and len(at) < total
                        else (": " + _e(", ".join(f"{p} = {v:g}" for p, v in at)) if at else "")
                    )
                    + "</td>"
                )
            h.append(
                f"<tr><td>{_e(f.id)}</td><td>{_e(f.statement)}</td>"
                f'<td class="{_verdict_class(f.holds)}">{_e(f.verdict)}</td>'
                f"<td>{_e(f.evidence)}</td>"
                f"{extra}</tr>"
            )
        h.append("</table>")

    if summary.side is not None:
        from servofunnel.paper.benches import side_by_side_html

        h.append(side_by_side_html(summary.side, figures))

    if summary.cells:
        cm = _cell_map(summary.cells)
        h.append("<h2>The paper's qualitative comparison, rebuilt from the runs</h2>")
        h.append(
            '<table id="comparison"><tr><th>rate</th>'
            + "".join(f"<th>{_e(c)}</th>" for c in TABLE_COLUMNS)
            + "</tr>"
        )
        for rate in TABLE_RATES:
            h.append(f"<tr><th>{_e(rate)}</th>")
            for col in TABLE_COLUMNS:
                c = cm[(rate, col)]
                ok = {"agrees": True, "disagrees": False}.get(c.agreement)
                h.append(
                    f'<td class="{_verdict_class(ok)}"><b>paper:</b> {_e(c.paper)}<br>'
                    f"<b>runs:</b> {_e(c.observed)}<br><b>verdict:</b> {_e(c.agreement)} "
                    f"({_e(c.basis)})</td>"
                )
            h.append("</tr>")
        h.append("</table>")

    h.append(
        '<h2>Runs and metrics</h2><table id="metrics"><tr><th>run</th><th>group</th>'
        "<th>controller</th><th>rate [Hz]</th><th>status</th><th>u_sum_t</th><th>e_sum_t</th>"
        "<th>sigma2_u_s</th><th>e_sum_s</th><th>left the funnel at [s]</th><th>run of</th></tr>"
    )
    for r in summary.runs:
        h.append(
            f"<tr><td>{_e(r.name)}</td><td>{_e(r.group)}</td><td>{_e(r.controller)}</td>"
            f'<td>{r.rate:g}</td><td class="{_verdict_class(r.status == "ok")}">{_e(r.status)}</td>'
            + "".join(f"<td>{_num(r.metrics[k])}</td>" for k in PAPER_METRICS)
            + f"<td>{_num(r.t_left_funnel)}</td>"
            + f"<td>{'the paper' if r.paper else 'beyond the paper'}</td></tr>"
        )
    h.append("</table>")

    h.append("<h2>Figures</h2>")
    for key, path in figures.items():
        if key == "sensitivity":
            continue
        cap = _FIGURE_CAPTIONS.get(key, key)
        h.append(
            f"<figure>{_img(path, cap)}<figcaption>{_e(cap)} (<code>figures/{_e(Path(path).stem)}"
            ".png / .pdf</code>)</figcaption></figure>"
        )

    if summary.sensitivity is not None:
        s = summary.sensitivity
        h.append("<h2>Sensitivity of the findings to the bench values the paper does not give</h2>")
        h.append(
            f"<p>One value changed at a time, all other values at their defaults; every setting "
            f"re-runs the paper's {len(PAPER_RUNS)} runs ({s.n_runs} simulations, {s.wall:.1f} s "
            "summed over the workers' tasks, the findings' evaluation included).</p>"
        )
        h.append(
            '<table id="sensitivity-ranges"><tr><th>bench value</th><th>values</th>'
            "<th>why this range"
            "</th></tr>"
        )
        params: dict[str, list[str]] = {}
        for p, v, d in s.rows:
            params.setdefault(p, []).append(f"{v:g}" + (" (default)" if d else ""))
        for p, vals in params.items():
            h.append(
                f"<tr><td>{_e(p)}</td><td>{_e(', '.join(vals))}</td>"
                f"<td>{_e(SENSITIVITY_RATIONALE.get(p, ''))}</td></tr>"
            )
        h.append("</table>")
        if "sensitivity" in figures:
            cap = _FIGURE_CAPTIONS["sensitivity"]
            h.append(
                f"<figure>{_img(figures['sensitivity'], cap)}"
                f"<figcaption>{_e(cap)}</figcaption></figure>"
            )
        h.append(
            '<table id="sensitivity"><tr><th>setting</th>'
            + "".join(f"<th>{_e(i)}</th>" for i in s.finding_ids)
            + "</tr>"
        )
        for (p, v, d), row, ev in zip(s.rows, s.verdicts, s.evidence):
            label = f"{p} = {v:g}" + (" (default)" if d else "")
            h.append(
                f"<tr><td>{_e(label)}</td>"
                + "".join(
                    f'<td class="{_verdict_class(x)}" title="{_e(t)}">'
                    f"{'holds' if x else 'fails'}</td>"
                    for x, t in zip(row, ev)
                )
                + "</tr>"
            )
        h.append("</table>")

    h.append(
        "<h2>The simulated bench</h2><p>Every value of the digital twin with its unit and source "
        "(paper, inferred from the paper's data, or assumed with its reason).</p>"
    )
    h.append('<table id="bench"><tr><th>value</th><th>used</th><th>unit</th><th>source</th></tr>')
    for k, d in bench.items():
        h.append(
            f"<tr><td>{_e(k)}</td><td>{_e(d.get('value'))}</td><td>{_e(d.get('unit', ''))}</td>"
            f"<td>{_e(d.get('source', ''))}</td></tr>"
        )
    h.append("</table>")
    if other_bench:
        h.append(
            "<p>Runs with other bench values (see their experiment files and run.json): "
            + _e(", ".join(other_bench))
            + ".</p>"
        )
    h.append(f"<script>{_SCRIPT}</script></body></html>")
    return "\n".join(h) + "\n"


def _side_rows(side: Any) -> list[tuple[str, str, str, str]]:
    from servofunnel.paper.benches import side_by_side_rows

    return side_by_side_rows(side)


def summary_text(summary: ReproduceSummary) -> str:
    """The short summary printed at the end of ``servofunnel reproduce``.

    Parameters
    ----------
    summary : ReproduceSummary
        The result of :func:`.reproduce.reproduce`.

    Returns
    -------
    str
    """
    lines = [
        f"{'run':26s} {'status':12s} {'left at [s]':>11s} {'e_sum_t':>10s} {'e_sum_s':>10s} "
        f"{'sigma2_u_s':>10s}"
    ]
    for r in summary.runs:
        lines.append(
            f"{r.name:26s} {r.status:12s} {_num(r.t_left_funnel):>11s} "
            f"{_num(r.metrics['e_sum_t']):>10s} {_num(r.metrics['e_sum_s']):>10s} "
            f"{_num(r.metrics['sigma2_u_s']):>10s}"
        )
    if summary.findings:
        lines.append("")
        s = summary.sensitivity
        for f in summary.findings:
            extra = (
                f"  (holds in {len(s.holds_at(f.id))}/{len(s.rows)} sensitivity settings)"
                if s
                else ""
            )
            lines.append(f"{f.id} {f.verdict:13s} {f.statement}{extra}")
    if summary.cells:
        agree = sum(c.agreement == "agrees" for c in summary.cells)
        lines.append(
            f"paper's table: {agree} of {len(summary.cells)} cells agree "
            + "("
            + ", ".join(f"{c.rate} {c.column}: {c.agreement}" for c in summary.cells)
            + ")"
        )
    if summary.side is not None:
        side = summary.side
        lines.append("")
        lines.append(
            f"{'robust (4 of 5 seeds)':22s} {'documented':>16s} {side.label + ' bench':>16s}"
        )
        for fid, _, a, b in _side_rows(side):
            lines.append(f"{fid:22s} {a:>16s} {b:>16s}")
    lines.append("")
    lines.append(
        f"main runs: {len(summary.runs)} in {summary.wall_main:.2f} s wall "
        f"({summary.sim_main:.2f} s summed over runs, incl. run files and per-run figures; "
        f"{summary.jobs} process(es))"
    )
    s = summary.sensitivity
    if s and s.n_runs:
        lines.append(
            f"sensitivity: {s.n_runs} simulations, {s.wall:.2f} s summed over the workers' "
            f"tasks ({1e3 * s.wall / s.n_runs:.0f} ms per 15 s run, findings included), "
            "alongside the main runs and the figures"
        )
    lines.append(f"total: {summary.wall_total:.2f} s; report: {summary.out / 'report.html'}")
    return "\n".join(lines) + "\n"
