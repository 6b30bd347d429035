"""The fleet report: one self-contained HTML page a team can mail around and open anywhere.

Figures are PNGs embedded as base64 data URIs, so the page has no side files to lose. Drawn
with matplotlib's Agg canvas on bare Figure objects (no pyplot): no display needed and no global
state shared with whatever else runs in the process.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from hetero_il_ros.core.alignment import (
    INCONSISTENT_ADVICE,
    MIN_LABEL_PRECISION,
    AlignmentOutcome,
    AlignmentQuery,
    AlignmentStatus,
)
from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.trust import LEVEL, Trust
from hetero_il_ros.tables import verdict_word

if TYPE_CHECKING:
    from hetero_il_ros.core.em import Stage1Result

STRIP_EPISODES = 12  # episodes per demonstrator in the score strips
KEEP_SCORE = 0.5  # the episode table suggests keeping an episode whose mean f is above this

DEFINITIONS = {
    "alpha": "α̂ (expertise) is the estimated fraction of an operator's samples that are optimal.",
    "f": "f(s, a), the score, is the learned probability that a state-action pair is optimal.",
    "heldout": "The held-out test: f is trained without 10 % of each operator's samples, then must predict "
    "them better than the operators' α̂ alone; a restart that fails it has learned nothing usable.",
}
PANEL_COLUMNS = 3

ALIGNMENT_VERDICTS = {
    AlignmentStatus.VERIFIED: (
        "the expert agreed with the predicted labels: f and α̂ are used as trained. The answers confirm "
        "which way round f is, not each operator's α̂: see the intervals and the trust verdict"
    ),
    AlignmentStatus.FLIPPED: (
        "a majority of the expert's answers said the labels were upside down: f and α̂ were flipped"
    ),
    AlignmentStatus.NO_ANSWER: "nobody answered the queries: the orientation of f is unverified",
    AlignmentStatus.INCONSISTENT: INCONSISTENT_ADVICE,
    AlignmentStatus.NOT_REQUESTED: (
        "no expert was asked: the orientation of f is unverified (f and 1 − f fit the data equally)"
    ),
    AlignmentStatus.TIMEOUT: "no verdict arrived before the scorer's timeout: the orientation of f is unverified",
}


@dataclass(frozen=True)
class ReportData:
    """Everything the page shows; per-demonstrator lists are aligned with `ids`."""

    ids: list[str]
    alpha: np.ndarray
    scores: list[np.ndarray]
    episodes: list[np.ndarray]  # episode of each scored sample
    steps: list[np.ndarray]  # step of each scored sample
    restarts: list[dict]  # RestartResult.summary() each, as in model.json "restarts"
    selected_restart: int
    dispersion_eps: float
    min_heldout_t: float
    alignment_status: str
    queries: Sequence[AlignmentQuery] = ()
    answers: Sequence[bool] | None = None  # per query: was the predicted label right
    answers_source: str = "the expert"
    true_alpha: np.ndarray | None = None
    labels: list[np.ndarray] | None = None  # ground truth per scored sample (simulated fleets)
    sources: dict[str, str] = field(default_factory=dict)  # shown at the top: fleet, run, ...
    skipped: Sequence[dict[str, str]] = ()  # bags left out of the fleet: demonstrator, bag, reason
    trust: Trust | None = None  # the verdict and intervals (trust.json); None: not assessed
    interval_level: float = LEVEL
    homogeneity: float | None = None  # nats/sample for whole-episode skill (core/pooling.py); None: no episodes
    pooled: bool = False  # f was pooled over episodes
    model_choice: dict | None = None  # auto: which model, and per operator which fit the answers kept
    clips: Sequence[tuple[str, bytes]] = ()  # (caption, GIF) of the best- and worst-scored episodes
    clip_note: str = ""  # why there are no clips, when a simulated fleet has none

    @classmethod
    def from_result(
        cls,
        result: Stage1Result,
        episodes: list[np.ndarray],
        steps: list[np.ndarray],
        true_alpha: np.ndarray | None = None,
        labels: list[np.ndarray] | None = None,
        sources: dict[str, str] | None = None,
        trust: Trust | None = None,
    ) -> ReportData:
        """From a fit in this process: the queries and answers are the ones actually exchanged;
        `trust`: assess(result, dataset)."""
        return cls(
            ids=list(result.ids),
            alpha=np.asarray(result.alpha),
            scores=list(result.scores),
            episodes=episodes,
            steps=steps,
            restarts=[r.summary() for r in result.restarts],
            selected_restart=result.selected,
            dispersion_eps=result.config.dispersion_eps,
            min_heldout_t=result.config.min_heldout_t,
            alignment_status=result.alignment.status,
            queries=result.alignment.queries,
            answers=result.alignment.label_correct or None,
            true_alpha=true_alpha,
            labels=labels,
            sources=sources or {},
            trust=trust,
            homogeneity=result.homogeneity,
            pooled=result.pooled,
            model_choice=result.model_choice,
        )


def write_report(
    path: str | Path, data: ReportData, learning_curves: dict[str, list[tuple[int, float]]] | None = None
) -> Path:
    """Render the page to `path` atomically; the learning-curve section appears only when curves are given."""
    sections = [
        _section(
            "Estimated expertise",
            f"<p>{DEFINITIONS['alpha']} Operators are ranked by α̂; the interval is a nominal "
            f"{data.interval_level:.0%} range for each α̂ (core/trust.py).</p>",
            _expertise_table(data),
            _figure(_expertise_figure(data)),
        ),
        _section(
            "Scores per demonstrator",
            "<p>Distribution of f(s, a) over each demonstrator's scored samples"
            + (", split by the ground-truth label." if data.labels is not None else ".")
            + "</p>",
            _figure(_histogram_figure(data)),
        ),
        _section(
            "Scores along episodes",
            f"<p>Each row is one episode (the first {STRIP_EPISODES} of each operator), each column one step, "
            "coloured by f: green optimal, red not"
            + ("; beside it the ground truth in the same colours." if data.labels is not None else ".")
            + " Click a column of the table to sort it: keep the episodes on top, review those at the bottom.</p>",
            _figure(_episode_figure(data)),
            _episode_table(data),
        ),
        *_clip_section(data),
        _section(
            "EM restarts", f"<p>{DEFINITIONS['heldout']}</p>", _restart_table(data), _figure(_restart_figure(data))
        ),
        _section("Alignment", _alignment_html(data)),
    ]
    if data.skipped:
        sections.insert(0, _section("Skipped bags", _skipped_table(data)))
    if learning_curves:
        sections.append(
            _section(
                "Trainer learning curves",
                "<p>Per-iteration progress of the policy trained on the scored data.</p>",
                _figure(_learning_curve_figure(learning_curves)),
            )
        )
    sources = "".join(f"<li>{html.escape(k)}: <code>{html.escape(v)}</code></li>" for k, v in data.sources.items())
    page = _PAGE.format(
        verdict=_verdict_html(data),
        summary=f"{len(data.ids)} demonstrators, {sum(len(s) for s in data.scores)} scored samples",
        sources=f"<ul>{sources}</ul>" if sources else "",
        body="\n".join(sections),
    )
    return atomic_write_text(path, page)


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Fleet report</title>
<style>
body {{ font-family: sans-serif; max-width: 1180px; margin: 1.5em auto; padding: 0 1em; color: #222; }}
h1 {{ margin-bottom: 0.2em; }} h2 {{ border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.6em; }}
table {{ border-collapse: collapse; margin: 0.6em 0; }}
th, td {{ border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }}
th {{ background: #f2f2f2; }} td:first-child, th:first-child {{ text-align: left; }}
td.text {{ text-align: left; }} .ok {{ color: #1a7f37; }} .bad {{ color: #b3261e; }} .caution {{ color: #8a5a00; }}
.verdict {{ padding: 0.3em 0.9em; border-left: 0.4em solid #888; background: #f7f7f7; }}
.verdict.ok, .verdict.bad {{ color: #222; }} .verdict.ok {{ border-left-color: #1a7f37; }}
.verdict.bad {{ border-left-color: #b3261e; }} .verdict p.ok, .verdict p.bad {{ font-size: 1.25em; margin: 0.4em 0; }}
.terms {{ color: #444; font-size: 0.95em; }}
img {{ max-width: 100%; }} .verdict ul {{ margin: 0.3em 0; }} th.sort {{ cursor: pointer; }}
.scroll {{ max-height: 24em; overflow-y: auto; display: inline-block; }}
</style>
<script>
function sortTable(th) {{
  const table = th.closest("table"), col = [...th.parentNode.children].indexOf(th);
  const rows = [...table.querySelectorAll("tr")].slice(1), asc = th.dataset.asc !== "1";
  const key = r => {{ const t = r.children[col].textContent; const n = parseFloat(t); return isNaN(n) ? t : n; }};
  rows.sort((a, b) => (key(a) > key(b) ? 1 : key(a) < key(b) ? -1 : 0) * (asc ? 1 : -1));
  th.dataset.asc = asc ? "1" : "0"; rows.forEach(r => table.appendChild(r));
}}
</script></head><body>
<h1>Fleet report</h1>
{verdict}
<p>{summary}</p>
{sources}
{body}
</body></html>
"""


def _verdict_html(data: ReportData) -> str:
    """The first thing on the page: can α̂ be acted on, why, and what to do when not."""
    accepted = sum(r["accepted"] for r in data.restarts)
    selected = next((r for r in data.restarts if r["restart"] == data.selected_restart), None)
    checks = [
        f"{accepted} of {len(data.restarts)} EM restarts passed the spread and held-out checks",
        f"alignment: {ALIGNMENT_VERDICTS.get(data.alignment_status, data.alignment_status)}",
    ]
    if selected is not None:
        checks.insert(
            1,
            f"held-out test: f predicts unseen samples better than α̂ alone by t = {selected['heldout_t']:.1f} "
            f"(needs more than {data.min_heldout_t:g})",
        )
    if data.homogeneity is not None:
        checks.append(
            f"skill within episodes looks {'constant' if data.homogeneity > 0 else 'mixed'} "
            f"({data.homogeneity:+.3f} nats/sample); scores were "
            + ("pooled over episodes" if data.pooled else "per sample")
        )
    if data.trust is None:
        head, css, advice = "Trust not assessed: this report was given no verdict.", "", ""
    else:
        widest = int(np.argmax(data.trust.high - data.trust.low))
        checks.append(
            f"uncertainty: the widest interval is {data.ids[widest]}'s, "
            f"{data.trust.low[widest]:.2f}–{data.trust.high[widest]:.2f}"
        )
        head = verdict_word(data.trust.trusted)
        css = "ok" if data.trust.trusted else "bad"
        advice = (
            ""
            if data.trust.trusted
            else "<p><b>Do not act on α̂ or the scores yet.</b> Each reason above says what to change: more "
            "samples or episodes per operator, more restarts, more alignment queries, or the other pooling rule; "
            "then score again.</p>"
        )
    reasons = "" if data.trust is None else "".join(f"<li>{html.escape(r)}</li>" for r in data.trust.reasons)
    cautions = "" if data.trust is None else "".join(f"<li>{html.escape(c)}</li>" for c in data.trust.cautions)
    if cautions:
        cautions = f"<p class='caution'><b>Caution</b></p><ul class='caution' id='cautions'>{cautions}</ul>"
    items = "".join(f"<li>{html.escape(c)}</li>" for c in checks)
    terms = " ".join(DEFINITIONS[k] for k in ("alpha", "f", "heldout"))
    return (
        f"<div class='verdict {css}' id='verdict'><p class='{css}'><b>{html.escape(head)}</b></p>"
        + (f"<ul class='{css}'>{reasons}</ul>" if reasons else "")
        + cautions
        + f"<p>Checks:</p><ul>{items}</ul>{advice}</div><p class='terms'><i>Terms.</i> {html.escape(terms)}</p>"
    )


def _clip_section(data: ReportData) -> list[str]:
    """The best- and worst-scored episodes as animations (simulated fleets), or why there are none."""
    if not data.clips and not data.clip_note:
        return []
    if not data.clips:
        return [_section("Best and worst episodes", f"<p>No clips: {html.escape(data.clip_note)}</p>")]
    cells = "".join(
        f"<figure style='display:inline-block;margin:0 1em 0 0'><img alt='{html.escape(caption)}' "
        f"src='data:image/gif;base64,{base64.b64encode(gif).decode()}'><figcaption>{html.escape(caption)}"
        "</figcaption></figure>"
        for caption, gif in data.clips
    )
    text = "<p>What the scores mean: the episode with the highest mean f next to the one with the lowest.</p>"
    return [_section("Best and worst episodes", text, cells)]


def _skipped_table(data: ReportData) -> str:
    rows = "".join(
        f"<tr><td>{html.escape(s['demonstrator'])}</td><td class='text'><code>{html.escape(s['bag'])}</code></td>"
        f"<td class='text'>{html.escape(s['reason'])}</td></tr>"
        for s in data.skipped
    )
    return (
        f"<p class='bad'>{len(data.skipped)} bag(s) could not be used and are not in this run.</p>"
        f"<table><tr><th>demonstrator</th><th>bag</th><th>reason</th></tr>{rows}</table>"
    )


def _section(title: str, *parts: str) -> str:
    return f"<section><h2>{html.escape(title)}</h2>\n" + "\n".join(parts) + "\n</section>"


def _figure(fig: Figure) -> str:
    buf = io.BytesIO()
    FigureCanvasAgg(fig).print_png(buf)
    alt = html.escape(fig.get_suptitle() or "figure")
    return f'<p><img alt="{alt}" src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()}"></p>'


def _panels(n: int, title: str, height: float = 2.6) -> tuple[Figure, list]:
    """A grid of n small panels, PANEL_COLUMNS wide; spare cells are hidden."""
    cols = min(PANEL_COLUMNS, n)
    rows = -(-n // cols)
    fig = Figure(figsize=(4.0 * cols, height * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(title)
    return fig, list(axes[:n])


def _ranking(data: ReportData) -> list[int]:
    return sorted(range(len(data.ids)), key=lambda i: -float(data.alpha[i]))


def _expertise_table(data: ReportData) -> str:
    head = "<tr><th>rank</th><th>demonstrator</th><th>scored samples</th><th>episodes</th><th>α̂</th>"
    if data.trust is not None:
        head += f"<th>{data.interval_level:.0%} interval</th>"
    if data.true_alpha is not None:
        head += "<th>α true</th><th>|error|</th>"
    rows = [head + "</tr>"]
    for rank, i in enumerate(_ranking(data), 1):
        episodes = len(np.unique(data.episodes[i]))
        row = (
            f"<tr><td>{rank}</td><td>{html.escape(data.ids[i])}</td><td>{len(data.scores[i])}</td>"
            f"<td>{episodes}</td><td>{data.alpha[i]:.3f}</td>"
        )
        if data.trust is not None:
            row += f"<td>{data.trust.low[i]:.3f}–{data.trust.high[i]:.3f}</td>"
        if data.true_alpha is not None:
            row += f"<td>{data.true_alpha[i]:.3f}</td><td>{abs(data.alpha[i] - data.true_alpha[i]):.3f}</td>"
        rows.append(row + "</tr>")
    return "<table>" + "".join(rows) + "</table>"


def _episode_table(data: ReportData) -> str:
    """Every episode by mean score, sortable: which to keep, which to look at."""
    head = "<tr><th class='sort' onclick='sortTable(this)'>demonstrator ⇅</th>"
    head += "".join(
        f"<th class='sort' onclick='sortTable(this)'>{h} ⇅</th>"
        for h in ["episode", "samples", "mean f", "share f > 0.5"]
        + (["truly optimal"] if data.labels is not None else [])
    )
    rows = []
    for i, demo_id in enumerate(data.ids):
        for ep in np.unique(data.episodes[i]):
            mask = data.episodes[i] == ep
            f = data.scores[i][mask]
            row = (
                f"<tr><td>{html.escape(demo_id)}</td><td>{int(ep)}</td><td>{int(mask.sum())}</td>"
                f"<td>{f.mean():.3f}</td><td>{(f > 0.5).mean():.2f}</td>"
            )
            if data.labels is not None:
                row += f"<td>{data.labels[i][mask].mean():.2f}</td>"
            verdict = "keep" if f.mean() > KEEP_SCORE else "review"
            rows.append(
                (float(f.mean()), row + f"<td class='text {'ok' if verdict == 'keep' else 'bad'}'>{verdict}</td></tr>")
            )
    rows.sort(key=lambda r: -r[0])
    caveat = "" if data.trust is not None and data.trust.trusted else " (untrusted fit: check before acting)"
    table = f"<table id='episodes'>{head}<th class='sort' onclick='sortTable(this)'>suggested{caveat} ⇅</th></tr>"
    return f"<div class='scroll'>{table}{''.join(r for _, r in rows)}</table></div>"


def _expertise_figure(data: ReportData) -> Figure:
    order = _ranking(data)
    data = replace(
        data,
        ids=[data.ids[i] for i in order],
        alpha=data.alpha[order],
        true_alpha=None if data.true_alpha is None else data.true_alpha[order],
        trust=None
        if data.trust is None
        else replace(data.trust, low=data.trust.low[order], high=data.trust.high[order]),
    )
    fig = Figure(figsize=(max(6.0, 1.1 * len(data.ids) + 2), 3.6), layout="constrained")
    ax = fig.subplots()
    x = np.arange(len(data.ids))
    width = 0.4 if data.true_alpha is not None else 0.6
    errors = None
    if data.trust is not None:  # asymmetric bars from α̂ to each bound
        errors = np.vstack([data.alpha - data.trust.low, data.trust.high - data.alpha]).clip(0)
    ax.bar(
        x - (width / 2 if data.true_alpha is not None else 0),
        data.alpha,
        width,
        yerr=errors,
        capsize=4,
        label="estimated α̂" + (f" ({data.interval_level:.0%} interval)" if errors is not None else ""),
    )
    if data.true_alpha is not None:
        ax.bar(x + width / 2, data.true_alpha, width, label="true α", color="0.6")
    ax.set_xticks(x, data.ids, rotation=30 if len(data.ids) > 6 else 0)
    ax.set_ylim(0, 1.22)  # headroom: the legend sits above the bars
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_xlabel("demonstrator (ranked by α̂)")
    ax.set_ylabel("expertise (fraction of optimal samples)")
    ax.legend(loc="upper center", ncols=2, frameon=False)
    fig.suptitle("Expertise per demonstrator")
    return fig


def _histogram_figure(data: ReportData) -> Figure:
    fig, axes = _panels(len(data.ids), "Score histograms")
    bins = np.linspace(0, 1, 26)
    for i, ax in enumerate(axes):
        s = data.scores[i]
        if data.labels is not None:
            lab = data.labels[i]
            ax.hist(
                [s[lab], s[~lab]],
                bins,
                stacked=True,
                label=["truly optimal", "truly suboptimal"],
                color=["tab:green", "tab:red"],
            )
        else:
            ax.hist(s, bins, color="tab:blue")
        ax.set_title(f"{data.ids[i]} (α̂ = {data.alpha[i]:.2f})", fontsize=10)
        ax.set_xlabel("score f(s, a)")
        ax.set_ylabel("samples")
    if data.labels is not None:
        axes[0].legend(fontsize=8)
    return fig


def _episode_strips(data: ReportData, i: int, values: np.ndarray) -> np.ndarray:
    """The first STRIP_EPISODES episodes of demonstrator i as rows of `values` by step (NaN past an episode's end)."""
    episodes = list(dict.fromkeys(data.episodes[i].tolist()))[:STRIP_EPISODES]
    steps = data.steps[i]
    width = int(max(steps[np.isin(data.episodes[i], episodes)].max(initial=0) + 1, 1))
    grid = np.full((len(episodes), width), np.nan)
    for row, ep in enumerate(episodes):
        mask = data.episodes[i] == ep
        grid[row, steps[mask].astype(int)] = values[mask]
    return grid


def _episode_figure(data: ReportData) -> Figure:
    from matplotlib import colormaps

    cmap = colormaps["RdYlGn"].with_extremes(bad="white")
    columns = 2 if data.labels is not None else 1
    fig = Figure(figsize=(11 if columns == 2 else 8, 1.2 + 0.95 * len(data.ids)), layout="constrained")
    axes = fig.subplots(len(data.ids), columns, squeeze=False, sharex=True)
    image = None
    for i, demo_id in enumerate(data.ids):
        panels = [(data.scores[i], "score f")]
        if data.labels is not None:
            panels.append((data.labels[i].astype(float), "ground truth (1 = optimal)"))
        for ax, (values, what) in zip(axes[i], panels, strict=True):
            grid = _episode_strips(data, i, values)
            image = ax.imshow(grid, aspect="auto", cmap=cmap, vmin=0, vmax=1, interpolation="nearest")
            ax.set_yticks([0, len(grid) - 1], ["1st", f"{len(grid)}th"] if len(grid) > 1 else ["1st", ""])
            ax.set_ylabel(f"{demo_id}\nepisode", fontsize=8)
            if i == 0:
                ax.set_title(what, fontsize=10)
    for ax in axes[-1]:
        ax.set_xlabel("step within episode")
    fig.colorbar(image, ax=axes, shrink=0.6, label="f (or truth): 0 suboptimal → 1 optimal")
    fig.suptitle("Scores along episodes")
    return fig


def _restart_table(data: ReportData) -> str:
    rows = [
        "<tr><th>restart</th><th>seed</th><th>Var(α̂)</th><th>held-out gain (nats)</th><th>held-out t</th>"
        "<th>final loss</th><th>seconds</th><th>verdict</th></tr>"
    ]
    for r in data.restarts:
        verdict = "selected" if r["restart"] == data.selected_restart else ("accepted" if r["accepted"] else "rejected")
        css = "ok" if r["accepted"] else "bad"
        rows.append(
            f"<tr><td>{r['restart']}</td><td>{r['seed']}</td><td>{r['dispersion']:.3g}</td>"
            f"<td>{r['heldout_gain']:.3g}</td><td>{r['heldout_t']:.1f}</td><td>{r['loss_curve'][-1]:.4f}</td>"
            f"<td>{r['seconds']:.1f}</td><td class='text {css}' title='{html.escape(r['reason'])}'>{verdict}</td></tr>"
        )
    return (
        f"<p>A restart is accepted when Var(α̂) &gt; {data.dispersion_eps:g} and f beats the priors on held-out "
        f"samples by t &gt; {data.min_heldout_t:g}; the accepted one with the largest held-out gain is selected.</p>"
        "<table>" + "".join(rows) + "</table>"
    )


def _restart_figure(data: ReportData) -> Figure:
    fig = Figure(figsize=(12, 3.6), layout="constrained")
    loss_ax, disp_ax, t_ax = fig.subplots(1, 3)
    x = np.arange(len(data.restarts))
    colors = ["tab:green" if r["accepted"] else "tab:red" for r in data.restarts]
    for r in data.restarts:
        selected = r["restart"] == data.selected_restart
        loss_ax.plot(
            np.arange(1, len(r["loss_curve"]) + 1),
            r["loss_curve"],
            lw=2.2 if selected else 1,
            label=f"restart {r['restart']}" + (" (selected)" if selected else ""),
        )
    loss_ax.set(title="Surrogate loss", xlabel="epoch", ylabel="training loss")
    loss_ax.legend(fontsize=7)
    disp_ax.bar(x, [max(r["dispersion"], 1e-12) for r in data.restarts], color=colors)
    disp_ax.axhline(data.dispersion_eps, color="k", ls="--", lw=1, label=f"ε = {data.dispersion_eps:g}")
    disp_ax.set_yscale("log")
    disp_ax.set(title="Expertise dispersion", xlabel="restart", ylabel="Var(α̂)")
    disp_ax.legend(fontsize=8)
    t_ax.bar(x, [np.nan_to_num(r["heldout_t"]) for r in data.restarts], color=colors)
    t_ax.axhline(data.min_heldout_t, color="k", ls="--", lw=1, label=f"minimum t = {data.min_heldout_t:g}")
    t_ax.set(title="Held-out gain over the priors", xlabel="restart", ylabel="t statistic")
    t_ax.legend(fontsize=8)
    for ax in (disp_ax, t_ax):
        ax.set_xticks(x, [str(r["restart"]) for r in data.restarts])
    fig.suptitle("EM restarts (green: accepted, red: rejected)")
    return fig


def _alignment_html(data: ReportData) -> str:
    verdict = ALIGNMENT_VERDICTS.get(data.alignment_status, data.alignment_status)
    out = f"<p><b>Verdict: {html.escape(data.alignment_status)}</b> — {html.escape(verdict)}.</p>"
    if not data.queries:
        return out + "<p>No alignment queries were asked.</p>"
    rows = [
        "<tr><th>demonstrator</th><th>sample</th><th>asked</th><th>score</th><th>predicted label</th>"
        f"<th>answer ({html.escape(data.answers_source)})</th></tr>"
    ]
    for i, q in enumerate(data.queries):
        if data.answers is None:
            answer = "—"
        else:
            answer = "<span class='ok'>right</span>" if data.answers[i] else "<span class='bad'>wrong</span>"
        label = "optimal" if q.predicted_optimal else "suboptimal"
        if q.contested:
            asked = "contested (the rival fit labels it otherwise)"
        else:
            asked = "label check (drawn at random)" if q.label_check else "orientation (confident)"
        rows.append(
            f"<tr><td>{html.escape(q.demonstrator_id)}</td><td>{q.index}</td><td class='text'>{asked}</td>"
            f"<td>{q.score:.3f}</td><td class='text'>{label}</td><td class='text'>{answer}</td></tr>"
        )
    if data.answers is not None:
        checked = AlignmentOutcome(AlignmentStatus(data.alignment_status), data.queries, tuple(data.answers))
        if checked.label_precision is not None:
            share, n = checked.label_precision
            out += (
                f"<p>Label checks: of {n} samples drawn at random from those called optimal, about {share:.0%} "
                f"are truly optimal by the expert's answers (fewer than {MIN_LABEL_PRECISION:.0%} marks the "
                "result untrusted).</p>"
            )
    out += _per_operator_html(data.model_choice)
    return out + "<p>Scores and labels as shown to the expert, before any flip.</p><table>" + "".join(rows) + "</table>"


def _per_operator_html(model_choice: dict | None) -> str:
    """What each contested operator's α̂ was taken from, with the answers behind it (core/rival.py); ''
    when none. A record without the two fits' α̂ shows the answers and the fit taken alone; one without
    the fits' names (written before they were recorded) has them in its keys."""
    contested = (model_choice or {}).get("per_operator")
    if not contested:
        return ""
    if not contested["operators"]:
        return f"<p>{html.escape(contested['reason'])}.</p>"
    first = next(iter(contested["operators"].values()))
    fits = contested.get("fits") or [k.removesuffix("_right") for k in first if k.endswith("_right")]
    columns = [f + "_right" for f in fits]
    head = "".join(f"<th>{html.escape(f)} labels right</th>" for f in fits)
    if "alpha" in first:
        columns += [f + "_alpha" for f in fits] + ["alpha"]
        head += "".join(f"<th>{html.escape(f)} α̂</th>" for f in fits) + "<th>α̂ kept</th>"
    rows = [f"<tr><th>demonstrator</th><th>contested samples</th>{head}<th>taken from</th></tr>"]
    for demo_id, entry in contested["operators"].items():
        cells = "".join(f"<td>{_cell(entry[c])}</td>" for c in columns)
        rows.append(
            f"<tr><td>{html.escape(demo_id)}</td><td>{entry['asked']}</td>{cells}"
            f"<td class='text'>{html.escape(entry['kept'])}</td></tr>"
        )
    return f"<p>{html.escape(contested['reason'])}.</p><table>" + "".join(rows) + "</table>"


def _cell(value: int | float) -> str:
    """A count as it is, an α̂ to three places."""
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def _learning_curve_figure(curves: dict[str, list[tuple[int, float]]]) -> Figure:
    fig, axes = _panels(len(curves), "Trainer learning curves")
    for ax, (name, points) in zip(axes, curves.items(), strict=True):
        it, value = np.asarray(points, float).reshape(-1, 2).T
        ax.plot(it, value, lw=1.2)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("iteration")
        ax.set_ylabel(name)
    return fig
