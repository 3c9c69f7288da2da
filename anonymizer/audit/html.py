"""The self-contained HTML audit report an ethics reviewer reads.

One file, no external resource: plots are PNGs drawn with matplotlib's Agg canvas (no pyplot,
no global state) and thumbnails are JPEG frames of the *mesh* videos only, all embedded as data
URLs. A few lines of script count the images that decoded, so a headless browser can prove the
page rendered with its plots (``data-images-loaded`` on ``<body>``).
"""

from __future__ import annotations

import base64
import io
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from anonymizer.audit.action import sample_indices
from anonymizer.audit.records import RunReport, Scenario
from anonymizer.audit.report import ACTION_GATE

logger = logging.getLogger(__name__)

_SCENARIO_LABELS = {
    Scenario.FLOOR: "different action,\ndifferent child",
    Scenario.SAME_ACTION_OTHER_CHILD: "same action,\ndifferent child",
    Scenario.SAME_CHILD: "same child\n(original vs mesh)",
    Scenario.CEILING: "same original\ndescribed twice",
}

_TEMPLATE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'">
<title>{{ 'DRY RUN - ' if report.stand_ins else '' }}Audit report: {{ report.pipeline }}</title>
<style>
body { font-family: sans-serif; margin: 2em; color: #222; max-width: 1100px; overflow-wrap: break-word; }
h1 { margin-bottom: 0.2em; } table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
td, th { border: 1px solid #ccc; padding: 4px 8px; text-align: left; font-size: 0.9em; }
.pass { color: #176317; font-weight: bold; } .fail { color: #b00020; font-weight: bold; }
.off { color: #8a5a00; font-weight: bold; } .nm { color: #666; font-style: italic; }
.decision { font-size: 1.4em; padding: 0.4em 0.8em; display: inline-block; border: 2px solid; }
.dryrun { color: #7a4a00; }
.banner { position: sticky; top: 0; z-index: 10; background: #fff3cd; color: #5c3c00; border: 2px solid #d39e00;
  padding: 0.5em 0.8em; margin: 0 0 1em; font-weight: bold; }
.flag { background: #fde7ea; border-left: 4px solid #b00020; padding: 0.3em 0.6em; }
img.plot { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; }
img.thumb { height: 150px; max-width: 100%; object-fit: contain; margin-right: 4px; border: 1px solid #ddd; }
.note { color: #555; font-size: 0.9em; }
@media print { .banner { position: fixed; top: 0; left: 0; right: 0; } body { margin-top: 4em; } }
@media (max-width: 640px) {
  body { margin: 0.6em; } p, li { overflow-wrap: anywhere; } td { overflow-wrap: break-word; }
  table.stack, table.stack tbody, table.stack tr, table.stack td { display: block; width: auto; }
  table.stack tr:first-child { display: none; }
  table.stack tr { border: 1px solid #ccc; margin-bottom: 0.6em; }
  table.stack td { border: none; border-bottom: 1px solid #eee; }
  table.stack td::before { content: attr(data-label) ": "; font-weight: bold; color: #555; }
}
</style></head>
<body data-images-expected="{{ images_expected }}">
{% if report.stand_ins %}<div class="banner" id="dry-run">DRY RUN: {{ report.stand_ins | join(', ') }} stood in for a model.
Their scores measure nothing; this report cannot pass and releases nobody on them.</div>{% endif %}
<h1>Audit report</h1>
<p class="note">Pipeline {{ report.pipeline }} &middot; report {{ report.report_version }} &middot; scope {{ report.scope.value }}.
Subjects appear under pseudonymous ids; no source frame, name or path is in this file.</p>
<p><span class="decision {{ decision_class }}">{{ report.decision }}</span>
<span class="note" id="released-count">{{ released | length }} of {{ fitted | length }} fitted subject(s) released{% if report.release | length > fitted | length %} ({{ report.release | selectattr('released') | list | length }} of {{ report.release | length }} sessions){% endif %}.</span></p>
{% for f in report.flags %}<p class="flag">Flagged: {{ f }}</p>{% endfor %}
{% if report.missing %}<h2>Missing measurements</h2><ul>{% for m in report.missing %}<li class="fail">{{ m }}</li>{% endfor %}</ul>{% endif %}
{% if report.switched_off %}<h2>Gates switched off</h2>
<p class="note">The pipeline switched these gates off; neither this report nor the release checks them.</p>
<ul>{% for g in report.switched_off %}<li><span class="off">{{ g.gate | replace('_', ' ') }}</span>: {{ g.reason }}</li>{% endfor %}</ul>{% endif %}

<h2>Release</h2>
<p class="note">The release holds exactly the subjects marked released here: the release gate reads these gates.</p>
{% if report.release %}<table class="stack" id="release"><tr><th>subject</th><th>clip</th><th>released</th><th>decided by</th></tr>
{% for e in report.release %}<tr><td data-label="subject">{{ e.subject_id }}</td><td data-label="clip">{{ e.clip_id }}</td>
<td data-label="released" class="{{ 'pass' if e.released else 'fail' }}">{{ 'released' if e.released else 'not released' }}</td>
<td data-label="decided by">{% if e.released %}every gate passed{% if report.switched_off %} (switched off, not checked: {{ report.switched_off | map(attribute='gate') | join(', ') | replace('_', ' ') }}){% endif %}{% if e.waived %} (waived: {{ e.waived | join(', ') }}){% endif %}{% else %}{{ e.decided_by | join('; ') }}{% endif %}</td></tr>{% endfor %}
</table>{% else %}<p class="fail">Nobody is released: no fitted subject reached the release gate.</p>{% endif %}

<h2>Run gates</h2>
<table class="stack"><tr><th>gate</th><th>value</th><th>threshold</th><th>result</th></tr>
{% for g in report.gates %}<tr><td data-label="gate">{{ g.name }}</td><td data-label="value">{{ fmt(g.value) }}</td><td data-label="threshold">{{ g.comparison }} {{ fmt(g.threshold) }}</td>
<td data-label="result" class="{{ 'pass' if g.passed else 'fail' }}">{{ 'pass' if g.passed else 'FAIL' }}</td></tr>{% endfor %}
</table>

{% if report.subjects %}<h2>Subjects</h2>
<table class="stack" id="subjects"><tr><th>subject</th><th>clip</th><th>action</th><th>failed gates</th><th>result</th></tr>
{% for s in report.subjects %}<tr><td data-label="subject">{{ s.subject_id }}</td><td data-label="clip">{{ s.clip_id }}</td><td data-label="action">{{ s.action or '' }}</td>
<td data-label="failed gates">{{ s.gates | rejectattr('passed') | map(attribute='name') | join('; ') }}</td>
<td data-label="result" class="{{ 'pass' if s.passed else 'fail' }}">{{ 'pass' if s.passed else 'FAIL' }}</td></tr>{% endfor %}
</table>{% endif %}

<h2>Does the mesh-only release still show what each child did?</h2>
{% if action %}<p class="note">Describer {{ action.describer }}, judge {{ action.judge }}, {{ action.clips }} clips. Means with bootstrap 95 % intervals.</p>
{% if action.stand_ins %}<p class="dryrun"><b>{{ action.stand_ins | join(', ') }}: stand-ins, not models.</b> The numbers below show the pipeline ran; they measure nothing.</p>{% endif %}
<table class="stack"><tr><th>scenario</th><th>similarity %</th><th>95 % interval</th><th>pairs</th></tr>
{% for name, iv in scenarios %}<tr><td data-label="scenario">{{ name }}</td>{% if iv %}<td data-label="similarity %">{{ '%.1f' % iv.mean }}</td><td data-label="95 % interval">{{ '%.1f' % iv.low }} - {{ '%.1f' % iv.high }}</td><td data-label="pairs">{{ iv.n }}</td>{% else %}<td colspan="3" class="fail">not measured</td>{% endif %}</tr>{% endfor %}
<tr><td data-label="scenario"><b>normalised preservation</b></td>{% if action.overall.normalised_preservation %}{% set n = action.overall.normalised_preservation %}<td data-label="value">{{ '%.3f' % n.mean }}</td><td data-label="95 % interval">{{ '%.3f' % n.low }} - {{ '%.3f' % n.high }}</td><td></td>{% else %}<td colspan="3" class="fail">not measured</td>{% endif %}</tr>
</table>
{% if action.failures %}<p class="fail">{{ action.failures | length }} model call(s) failed:</p><ul>{% for f in action.failures %}<li>{{ f.clip_id }}: {{ f.what }}: {{ f.problem }}</li>{% endfor %}</ul>{% endif %}
{% else %}{% if 'action_preservation' in off %}<p class="off">Action preservation was not measured: its gate is switched off ({{ off['action_preservation'] }}).</p>{% else %}<p class="fail">Action preservation was not measured in this report.</p>{% endif %}{% endif %}
{% for p in plots.action %}<img class="plot" alt="{{ p.alt }}" src="{{ p.src }}">{% endfor %}

<h2>Mesh-video agreement with the fit (not accuracy)</h2>
<p class="note">Keypoints re-detected on the mesh video, compared with the detections the fit was fitted to: PCK@0.1 per joint
group, and the correlation of each limb's joint-angle time series. This checks that the mesh video shows the fit. It is
<b>not accuracy</b>: no ground truth is involved, and a fit that is wrong in the same way as the detections agrees fully
(accuracy against ground truth is what <code>anonymizer eval</code> measures, on clips that have it).
"not measured" means too few frames or a limb that hardly moved; it is not r = 0.</p>
<table class="stack" id="agreement"><tr><th>clip</th><th>subject</th><th>agreement PCK@0.05</th><th>agreement PCK@0.1</th><th>mean angle r</th><th>re-detected</th><th>result</th></tr>
{% for c in report.clips %}{% for t in c.tracks %}<tr class="track"><td data-label="clip">{{ c.clip_id }}</td><td data-label="subject">{{ t.subject_id }}</td>
{% if t.frames_compared %}<td data-label="agreement PCK@0.05">{{ '%.2f' % t.pck_005 }}</td><td data-label="agreement PCK@0.1">{{ '%.2f' % t.pck_010 }}</td>{% else %}<td data-label="agreement PCK@0.05">{{ nm }}</td><td data-label="agreement PCK@0.1">{{ nm }}</td>{% endif %}
<td data-label="mean angle r">{{ fmt(mean_r(t), '%.2f') }}</td><td data-label="re-detected">{% if t.frames_compared %}{{ '%.0f' % (100 * t.redetected_fraction) }} %{% else %}{{ nm }}{% endif %}</td>
<td data-label="result" class="{{ 'pass' if t.passed else 'fail' }}">{{ 'pass' if t.passed else 'FAIL' }}</td></tr>{% endfor %}{% endfor %}
{% if not report.clips | map(attribute='tracks') | select | list %}<tr><td colspan="7" data-label="agreement">{{ nm }}: no fitted track was audited</td></tr>{% endif %}
</table>
{% for c in report.clips if c.redetect_every > 1 %}<p class="note">Clip {{ c.clip_id }}: agreement measured on one frame in {{ c.redetect_every }} (frames 0, {{ c.redetect_every }}, {{ 2 * c.redetect_every }}, ...{% if c.tracks %}; up to {{ c.tracks | map(attribute='frames_compared') | max }} frames per track{% endif %}); the pixel and metadata checks saw every frame.</p>
{% endfor %}{% for p in plots.kinematics %}<img class="plot" alt="{{ p.alt }}" src="{{ p.src }}">{% endfor %}

<h2>Could anyone find out who the child is?</h2>
<h3>Pixels and metadata</h3>
<table class="stack" id="pixels"><tr><th>clip</th><th>frames checked</th><th>worst unexplained share</th><th>largest unexplained patch</th><th>worst source similarity</th><th>result</th></tr>
{% for c in report.clips %}{% set l = c.pixel_leak %}<tr class="clip"><td data-label="clip">{{ c.clip_id }}</td><td data-label="frames checked">{{ l.frames_checked }}</td>
{% if l.frames_checked %}<td data-label="worst unexplained share">{{ '%.4f' % l.worst_unexplained_fraction }}</td><td data-label="largest unexplained patch">{{ l.worst_unexplained_region_px }} px</td>{% else %}<td data-label="worst unexplained share">{{ nm }}</td><td data-label="largest unexplained patch">{{ nm }}</td>{% endif %}
<td data-label="worst source similarity">{{ fmt(l.worst_source_similarity if l.source_compared else none) }}</td>
<td data-label="result" class="{{ 'pass' if l.passed else 'fail' }}">{{ 'pass' if l.passed else 'FAIL' }}</td></tr>{% endfor %}
</table>
<p>Metadata scan: {{ report.privacy.scanned_files }} files, {{ report.privacy.findings | length }} finding(s), {{ report.privacy.audio_streams_in_outputs }} audio stream(s):
<span class="{{ 'pass' if report.privacy.passed else 'fail' }}">{{ 'pass' if report.privacy.passed else 'FAIL' }}</span></p>
{% if report.privacy.findings %}<ul>{% for f in report.privacy.findings %}<li>{{ f.file }}: {{ f.what }}</li>{% endfor %}</ul>{% endif %}
<h3>Re-identification (linkage attack across clips)</h3>
{% if reid %}<table class="stack" id="linkage"><tr><th>features</th><th>mitigation</th><th>probes</th><th>top-1</th><th>chance</th></tr>
{% for when, rows in [('none (fitted shapes)', reid.before), (reid.mitigation ~ ' (released shapes)', reid.after)] %}{% for r in rows %}<tr><td data-label="features">{{ r.features }}</td><td data-label="mitigation">{{ when }}</td><td data-label="probes">{{ r.probes }}</td><td data-label="top-1">{{ fmt(r.top1) }}</td><td data-label="chance">{{ fmt(r.chance) }}</td></tr>{% endfor %}{% endfor %}
</table>
<p>The release holds the shapes of the "{{ reid.mitigation }}" rows: its mesh videos, shards, heights and 3D joints show them. Kinematic cost of the mitigation: mean distance of the released joints from the fitted ones {{ fmt(reid.kinematic_cost_mpjpe_mm) }}{{ ' mm' if reid.kinematic_cost_mpjpe_mm is not none else '' }};
change of their projections' agreement with the detections (PCK@0.1, not accuracy) {{ fmt(reid.kinematic_cost_pck_010) }}.</p>
{% else %}{% if 'reidentification' in off %}<p class="off">Re-identification was not measured: its gate is switched off ({{ off['reidentification'] }}).</p>{% else %}<p class="fail">Re-identification was not measured in this report.</p>{% endif %}{% endif %}
{% for p in plots.reid %}<img class="plot" alt="{{ p.alt }}" src="{{ p.src }}">{% endfor %}

<h2>Mesh videos (thumbnails)</h2>
<p class="note">Frames of the rendered mesh videos only; never a source frame.</p>
{% for clip_id, thumbs in thumbnails %}<p>{{ clip_id }}<br>{% for t in thumbs %}<img class="thumb" alt="mesh frame of {{ clip_id }}" src="{{ t }}">{% endfor %}</p>{% endfor %}
{% if report.stand_ins %}<div class="banner">DRY RUN: {{ report.stand_ins | join(', ') }} stood in for a model. Not a decision.</div>{% endif %}
<script>
(function () {
  function count() {
    var imgs = document.images, ok = 0;
    for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; } }
    document.body.setAttribute("data-images-loaded", String(ok));
  }
  window.addEventListener("load", count);
  count();
})();
</script>
</body></html>
"""


def _png(fig) -> str:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    out = io.BytesIO()
    fig.savefig(out, format="png", dpi=100, bbox_inches="tight", metadata={"Software": None})
    return "data:image/png;base64," + base64.b64encode(out.getvalue()).decode("ascii")


def _figure(width: float = 8.0, height: float = 3.6):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height))


NOT_MEASURED = "not measured"


def _not_measured(ax, x: float, size: int = 8) -> None:
    """Write "not measured" upright at ``x`` (data) across the axes' height, where a bar would be:
    an empty slot must not read as a zero."""
    from matplotlib.transforms import blended_transform_factory

    where = blended_transform_factory(ax.transData, ax.transAxes)
    ax.text(x, 0.5, NOT_MEASURED, transform=where, rotation=90, ha="center", va="center", fontsize=size, color="#666666")


def _interval_bars(ax, labels: Sequence[str], intervals, ylabel: str) -> None:
    x = np.arange(len(labels))
    means = [iv.mean if iv else np.nan for iv in intervals]
    err = np.array([[iv.mean - iv.low, iv.high - iv.mean] if iv else [0, 0] for iv in intervals]).T
    ax.bar(x, means, yerr=err, capsize=4, color="#6c8ebf")
    for xi, iv in zip(x, intervals):
        if iv is None:
            _not_measured(ax, xi)
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_xlim(-0.6, len(labels) - 0.4)  # an unmeasured slot at either end stays inside the axes
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def action_figures(report: RunReport) -> list[tuple[str, object]]:
    """(alt text, matplotlib Figure) of the action-preservation plots."""
    action = report.action_preservation
    if action is None:
        return []
    figures = []
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    _interval_bars(ax, [_SCENARIO_LABELS[s] for s in Scenario], [action.overall.scenarios.get(s) for s in Scenario], "similarity (%)")
    ax.set_ylim(0, 100)
    title = "Description similarity in the four scenarios (95 % intervals)"
    ax.set_title(title + (" - DRY RUN, stand-in adapters" if action.stand_ins else ""))
    figures.append(("action scenarios", fig))
    if action.per_action:
        fig = _figure()
        ax = fig.add_subplot(1, 1, 1)
        names = list(action.per_action)
        _interval_bars(ax, names, [action.per_action[a].normalised_preservation for a in names], "normalised preservation")
        threshold = report_gate(report)
        if threshold is not None:
            ax.axhline(threshold, color="#b00020", linestyle="--", linewidth=1)
        ax.set_title("Normalised action preservation per action" + (" (dashed: gate)" if threshold is not None else " (gate switched off)"))
        figures.append(("preservation per action", fig))
    return figures


def report_gate(report: RunReport) -> float | None:
    """Threshold of the action-preservation gate (None: the gate is switched off)."""
    for gate in report.gates + [g for s in report.subjects for g in s.gates]:
        if gate.name.startswith(ACTION_GATE):
            return gate.threshold
    return None


def kinematic_figures(report: RunReport) -> list[tuple[str, object]]:
    """(alt text, Figure) of mesh-video agreement per joint group and joint-angle correlation per limb.

    A slot with nothing measured says "not measured"; every measured value also gets a dot, so
    r = 0 shows as a dot on the zero line, unlike an empty slot."""
    tracks = [(c.clip_id, t) for c in report.clips for t in c.tracks]
    if not tracks:
        return []
    figures = []
    for title, attr, ylabel in (
        ("Mesh-video agreement with the fit, PCK@0.1 per joint group (not accuracy)", "pck_010_by_group", "agreement PCK@0.1"),
        ("Joint-angle correlation per limb, fit's detections vs mesh video (not accuracy)", "angle_correlation", "Pearson r"),
    ):
        keys = sorted({k for _, t in tracks for k in getattr(t, attr)})
        fig = _figure(9.0, 3.6)
        ax = fig.add_subplot(1, 1, 1)
        ax.set_ylim(-1.0 if attr == "angle_correlation" else 0.0, 1.0)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        if not keys:
            ax.text(0.5, 0.5, NOT_MEASURED, transform=ax.transAxes, ha="center", va="center", fontsize=14, color="#666666")
            ax.set_xticks([])
            figures.append((title, fig))
            continue
        width = 0.8 / len(tracks)
        x = np.arange(len(keys))
        repeated = len({t.subject_id for _, t in tracks}) < len(tracks)  # a subject in several clips
        for n, (clip_id, track) in enumerate(tracks):
            values = [getattr(track, attr).get(k) for k in keys]
            slots = x + n * width
            label = f"{track.subject_id} ({clip_id})" if repeated else track.subject_id
            bars = ax.bar(slots, [np.nan if v is None else v for v in values], width, label=label)
            colour = bars.patches[0].get_facecolor() if bars.patches else "black"
            measured = [(xi, v) for xi, v in zip(slots, values) if v is not None]
            if measured:
                ax.scatter([m[0] for m in measured], [m[1] for m in measured], s=14, color=[colour], edgecolors="black", zorder=3)
            for xi, v in zip(slots, values):
                if v is None:
                    _not_measured(ax, xi, 7)
        if attr == "angle_correlation":
            ax.axhline(0.0, color="black", linewidth=0.6)
        ax.set_xticks(x + 0.4 - width / 2, [k.replace("_", "\n") for k in keys], fontsize=8)
        ax.set_xlim(-width / 2 - 0.15, len(keys) - 0.2 - width / 2 + 0.15)  # every slot inside, measured or not
        ax.grid(axis="y", alpha=0.3)
        if len(tracks) <= 8:
            ax.legend(fontsize=7, ncol=2)
        figures.append((title, fig))
    return figures


def reid_figures(report: RunReport) -> list[tuple[str, object]]:
    reid = report.reidentification
    if reid is None or not reid.before:
        return []
    fig = _figure(7.0, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    names = [r.features for r in reid.before]
    x = np.arange(len(names))
    after = {r.features: r for r in reid.after}
    before_top1 = [r.top1 for r in reid.before]
    after_top1 = [after[n].top1 if n in after else None for n in names]
    ax.bar(x - 0.2, [np.nan if v is None else v for v in before_top1], 0.4, label="top-1, fitted shapes", color="#b85450")
    ax.bar(x + 0.2, [np.nan if v is None else v for v in after_top1], 0.4, label=f"top-1, {reid.mitigation} (released)", color="#6c8ebf")
    for xi, (b, a) in enumerate(zip(before_top1, after_top1)):
        if b is None:
            _not_measured(ax, xi - 0.2)
        if a is None:
            _not_measured(ax, xi + 0.2)
        elif b is not None and a > b:
            ax.annotate("raised", (xi + 0.2, a), xytext=(0, 4), textcoords="offset points", ha="center", fontsize=8, color="#b00020")
    ax.scatter(x, [r.chance if r.chance is not None else np.nan for r in reid.before], color="black", zorder=3, label="chance")
    ax.set_xticks(x, names)
    ax.set_xlim(-0.6, len(names) - 0.4)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("share of probes re-identified")
    ax.set_title("Linkage attack across clips")
    ax.legend(fontsize=8)
    return [("re-identification", fig)]


def _pngs(figures) -> list[dict]:
    return [{"alt": alt, "src": _png(fig)} for alt, fig in figures]


def thumbnail_frames(video: Path, n_frames: int, count: int) -> list[np.ndarray]:
    """The ``count`` frames spread over a mesh video of ``n_frames`` that the report shows as
    its thumbnails (the video read once, front to back, up to the last of them)."""
    from anonymizer.render.video import read_video_frames

    wanted = set(sample_indices(n_frames, count))
    out = []
    for index, frame in enumerate(read_video_frames(video)):
        if index in wanted:
            out.append(frame)
        if index >= max(wanted, default=-1):
            break
    return out


def thumbnail_urls(frames: Sequence[np.ndarray], height_px: int = 150) -> list[str]:
    """Data URLs of mesh-video frames, shrunk to ``height_px``."""
    from anonymizer.audit.adapters.base import encode_jpeg

    out = []
    for frame in frames:
        side = max(1, round(height_px * max(frame.shape[:2]) / frame.shape[0]))
        out.append("data:image/jpeg;base64," + base64.b64encode(encode_jpeg(frame, side)).decode("ascii"))
    return out


NOT_MEASURED_HTML = '<span class="nm">not measured</span>'


def _fmt(value, pattern: str = "%.3g"):
    """A figure for the page; None (nothing measured) reads "not measured", never a number."""
    from markupsafe import Markup

    if value is None:
        return Markup(NOT_MEASURED_HTML)
    if isinstance(value, float):
        return pattern % value
    return str(value)


def _mean_r(track) -> float | None:
    measured = [c for c in track.angle_correlation.values() if c is not None]
    return float(np.mean(measured)) if measured else None


def render_html(report: RunReport, thumbnails: dict[str, list[np.ndarray]]) -> str:
    """The whole report as one HTML document (``thumbnails``: clip id -> mesh-video frames)."""
    import jinja2

    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    template = env.from_string(_TEMPLATE)
    plots = {"action": _pngs(action_figures(report)), "kinematics": _pngs(kinematic_figures(report)), "reid": _pngs(reid_figures(report))}
    thumbs = [(clip_id, thumbnail_urls(frames)) for clip_id, frames in sorted(thumbnails.items())]
    action = report.action_preservation
    scenarios = [(_SCENARIO_LABELS[s].replace("\n", " "), action.overall.scenarios.get(s)) for s in Scenario] if action else []
    images = sum(len(p) for p in plots.values()) + sum(len(t) for _, t in thumbs)
    decision_class = "dryrun" if report.stand_ins else ("pass" if report.passed else "fail")
    return template.render(
        report=report,
        action=action,
        reid=report.reidentification,
        scenarios=scenarios,
        plots=plots,
        thumbnails=thumbs,
        images_expected=images,
        decision_class=decision_class,
        released=sorted({e.subject_id for e in report.release if e.released}),
        fitted=sorted({e.subject_id for e in report.release}),
        off={g.gate: g.reason for g in report.switched_off},
        mean_r=_mean_r,
        fmt=_fmt,
        nm=_fmt(None),
    )


def write_html_report(report: RunReport, thumbnails: dict[str, list[np.ndarray]], path, tokens, secret: bytes) -> None:
    """Render the report and write it to ``path``, after scanning the page for every source token
    and the secret (:func:`anonymizer.audit.privacy.scan_bytes`); nothing is written on a finding."""
    from pathlib import Path

    from anonymizer.audit.privacy import scan_bytes
    from anonymizer.core.errors import PrivacyError
    from anonymizer.core.sealing import write_text_sealed

    path = Path(path)
    html = render_html(report, thumbnails)
    findings = scan_bytes(path.name, html.encode("utf-8"), list(tokens), secret)
    if findings:
        raise PrivacyError("the audit report would hold " + ", ".join(sorted({f.what for f in findings})) + "; nothing was written")
    write_text_sealed(path, html)
