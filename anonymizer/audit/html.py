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
from typing import Sequence

import numpy as np

from anonymizer.audit.records import RunReport, Scenario

logger = logging.getLogger(__name__)

_SCENARIO_LABELS = {
    Scenario.FLOOR: "different action,\ndifferent child",
    Scenario.SAME_ACTION_OTHER_CHILD: "same action,\ndifferent child",
    Scenario.SAME_CHILD: "same child\n(original vs mesh)",
    Scenario.CEILING: "same original\ndescribed twice",
}

_TEMPLATE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'">
<title>Audit report: {{ report.pipeline }}</title>
<style>
body { font-family: sans-serif; margin: 2em; color: #222; max-width: 1100px; }
h1 { margin-bottom: 0.2em; } table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
td, th { border: 1px solid #ccc; padding: 4px 8px; text-align: left; font-size: 0.9em; }
.pass { color: #176317; font-weight: bold; } .fail { color: #b00020; font-weight: bold; }
.decision { font-size: 1.4em; padding: 0.4em 0.8em; display: inline-block; border: 2px solid; }
img.plot { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; }
img.thumb { height: 150px; margin-right: 4px; border: 1px solid #ddd; }
.note { color: #555; font-size: 0.9em; }
</style></head>
<body data-images-expected="{{ images_expected }}">
<h1>Audit report</h1>
<p class="note">Pipeline {{ report.pipeline }} &middot; report {{ report.report_version }} &middot; scope {{ report.scope.value }}.
Subjects appear under pseudonymous ids; no source frame, name or path is in this file.</p>
<p><span class="decision {{ 'pass' if report.passed else 'fail' }}">{{ decision }}</span></p>
{% if report.missing %}<h2>Missing measurements</h2><ul>{% for m in report.missing %}<li class="fail">{{ m }}</li>{% endfor %}</ul>{% endif %}

<h2>Run gates</h2>
<table><tr><th>gate</th><th>value</th><th>threshold</th><th>result</th></tr>
{% for g in report.gates %}<tr><td>{{ g.name }}</td><td>{{ fmt(g.value) }}</td><td>{{ g.comparison }} {{ fmt(g.threshold) }}</td>
<td class="{{ 'pass' if g.passed else 'fail' }}">{{ 'pass' if g.passed else 'FAIL' }}</td></tr>{% endfor %}
</table>

{% if report.subjects %}<h2>Subjects</h2>
<table><tr><th>subject</th><th>clip</th><th>action</th><th>failed gates</th><th>result</th></tr>
{% for s in report.subjects %}<tr><td>{{ s.subject_id }}</td><td>{{ s.clip_id }}</td><td>{{ s.action or '' }}</td>
<td>{{ s.gates | rejectattr('passed') | map(attribute='name') | join('; ') }}</td>
<td class="{{ 'pass' if s.passed else 'fail' }}">{{ 'pass' if s.passed else 'FAIL' }}</td></tr>{% endfor %}
</table>{% endif %}

<h2>Does the mesh-only release still show what each child did?</h2>
{% if action %}<p class="note">Describer {{ action.describer }}, judge {{ action.judge }}, {{ action.clips }} clips. Means with bootstrap 95 % intervals.</p>
<table><tr><th>scenario</th><th>similarity %</th><th>95 % interval</th><th>pairs</th></tr>
{% for name, iv in scenarios %}<tr><td>{{ name }}</td>{% if iv %}<td>{{ '%.1f' % iv.mean }}</td><td>{{ '%.1f' % iv.low }} - {{ '%.1f' % iv.high }}</td><td>{{ iv.n }}</td>{% else %}<td colspan="3" class="fail">no scores</td>{% endif %}</tr>{% endfor %}
<tr><th>normalised preservation</th>{% if action.overall.normalised_preservation %}{% set n = action.overall.normalised_preservation %}<td>{{ '%.3f' % n.mean }}</td><td>{{ '%.3f' % n.low }} - {{ '%.3f' % n.high }}</td><td></td>{% else %}<td colspan="3" class="fail">not measured</td>{% endif %}</tr>
</table>
{% if action.failures %}<p class="fail">{{ action.failures | length }} model call(s) failed:</p><ul>{% for f in action.failures %}<li>{{ f.clip_id }}: {{ f.what }}: {{ f.problem }}</li>{% endfor %}</ul>{% endif %}
{% else %}<p class="fail">Action preservation was not measured in this report.</p>{% endif %}
{% for p in plots.action %}<img class="plot" alt="{{ p.alt }}" src="{{ p.src }}">{% endfor %}

<h2>Kinematic fidelity</h2>
<p class="note">Keypoints re-detected on the mesh video against the original's: PCK@0.1 per joint group, and the correlation of each limb's joint-angle time series.</p>
<table><tr><th>clip</th><th>subject</th><th>PCK@0.05</th><th>PCK@0.1</th><th>re-detected</th><th>result</th></tr>
{% for c in report.clips %}{% for t in c.tracks %}<tr><td>{{ c.clip_id }}</td><td>{{ t.subject_id }}</td><td>{{ '%.2f' % t.pck_005 }}</td><td>{{ '%.2f' % t.pck_010 }}</td><td>{{ '%.0f' % (100 * t.redetected_fraction) }} %</td>
<td class="{{ 'pass' if t.passed else 'fail' }}">{{ 'pass' if t.passed else 'FAIL' }}</td></tr>{% endfor %}{% endfor %}
</table>
{% for p in plots.kinematics %}<img class="plot" alt="{{ p.alt }}" src="{{ p.src }}">{% endfor %}

<h2>Could anyone find out who the child is?</h2>
<h3>Pixels and metadata</h3>
<table><tr><th>clip</th><th>frames checked</th><th>worst unexplained share</th><th>largest unexplained patch</th><th>worst source similarity</th><th>result</th></tr>
{% for c in report.clips %}{% set l = c.pixel_leak %}<tr><td>{{ c.clip_id }}</td><td>{{ l.frames_checked }}</td><td>{{ '%.4f' % l.worst_unexplained_fraction }}</td><td>{{ l.worst_unexplained_region_px }} px</td><td>{{ fmt(l.worst_source_similarity) }}</td>
<td class="{{ 'pass' if l.passed else 'fail' }}">{{ 'pass' if l.passed else 'FAIL' }}</td></tr>{% endfor %}
</table>
<p>Metadata scan: {{ report.privacy.scanned_files }} files, {{ report.privacy.findings | length }} finding(s), {{ report.privacy.audio_streams_in_outputs }} audio stream(s):
<span class="{{ 'pass' if report.privacy.passed else 'fail' }}">{{ 'pass' if report.privacy.passed else 'FAIL' }}</span></p>
{% if report.privacy.findings %}<ul>{% for f in report.privacy.findings %}<li>{{ f.file }}: {{ f.what }}</li>{% endfor %}</ul>{% endif %}
<h3>Re-identification (linkage attack across clips)</h3>
{% if reid %}<table><tr><th>features</th><th>mitigation</th><th>probes</th><th>top-1</th><th>chance</th></tr>
{% for when, rows in [('none (fitted shapes)', reid.before), (reid.mitigation ~ ' (released shapes)', reid.after)] %}{% for r in rows %}<tr><td>{{ r.features }}</td><td>{{ when }}</td><td>{{ r.probes }}</td><td>{{ fmt(r.top1) }}</td><td>{{ fmt(r.chance) }}</td></tr>{% endfor %}{% endfor %}
</table>
<p>The release holds the shapes of the "{{ reid.mitigation }}" rows: its mesh videos, shards, heights and 3D joints show them. Kinematic cost of the mitigation: the released joints lie {{ fmt(reid.kinematic_cost_mpjpe_mm) }} mm from the fitted ones on average; PCK@0.1 of their projections changes by {{ fmt(reid.kinematic_cost_pck_010) }}.</p>
{% else %}<p class="fail">Re-identification was not measured in this report.</p>{% endif %}
{% for p in plots.reid %}<img class="plot" alt="{{ p.alt }}" src="{{ p.src }}">{% endfor %}

<h2>Mesh videos (thumbnails)</h2>
<p class="note">Frames of the rendered mesh videos only; never a source frame.</p>
{% for clip_id, thumbs in thumbnails %}<p>{{ clip_id }}<br>{% for t in thumbs %}<img class="thumb" alt="mesh frame of {{ clip_id }}" src="{{ t }}">{% endfor %}</p>{% endfor %}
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


def _interval_bars(ax, labels: Sequence[str], intervals, ylabel: str) -> None:
    x = np.arange(len(labels))
    means = [iv.mean if iv else np.nan for iv in intervals]
    err = np.array([[iv.mean - iv.low, iv.high - iv.mean] if iv else [0, 0] for iv in intervals]).T
    ax.bar(x, means, yerr=err, capsize=4, color="#6c8ebf")
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def action_plots(report: RunReport) -> list[dict]:
    action = report.action_preservation
    if action is None:
        return []
    plots = []
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    _interval_bars(ax, [_SCENARIO_LABELS[s] for s in Scenario], [action.overall.scenarios.get(s) for s in Scenario], "similarity (%)")
    ax.set_ylim(0, 100)
    ax.set_title("Description similarity in the four scenarios (95 % intervals)")
    plots.append({"alt": "action scenarios", "src": _png(fig)})
    if action.per_action:
        fig = _figure()
        ax = fig.add_subplot(1, 1, 1)
        names = list(action.per_action)
        _interval_bars(ax, names, [action.per_action[a].normalised_preservation for a in names], "normalised preservation")
        ax.axhline(report_gate(report), color="#b00020", linestyle="--", linewidth=1)
        ax.set_title("Normalised action preservation per action (dashed: gate)")
        plots.append({"alt": "preservation per action", "src": _png(fig)})
    return plots


def report_gate(report: RunReport) -> float:
    for gate in report.gates:
        if gate.name.startswith("normalised action preservation"):
            return gate.threshold
    return 0.5


def kinematic_plots(report: RunReport) -> list[dict]:
    tracks = [(c.clip_id, t) for c in report.clips for t in c.tracks]
    if not tracks:
        return []
    plots = []
    for title, attr, ylabel in (
        ("PCK@0.1 per joint group", "pck_010_by_group", "PCK@0.1"),
        ("Joint-angle correlation per limb (original vs mesh video)", "angle_correlation", "Pearson r"),
    ):
        keys = sorted({k for _, t in tracks for k in getattr(t, attr)})
        if not keys:
            continue
        fig = _figure(9.0, 3.6)
        ax = fig.add_subplot(1, 1, 1)
        width = 0.8 / len(tracks)
        x = np.arange(len(keys))
        for n, (_, track) in enumerate(tracks):
            values = [getattr(track, attr).get(k) for k in keys]
            ax.bar(x + n * width, [np.nan if v is None else v for v in values], width, label=track.subject_id)
        ax.set_xticks(x + 0.4 - width / 2, [k.replace("_", "\n") for k in keys], fontsize=8)
        ax.set_ylim(-1.0 if attr == "angle_correlation" else 0.0, 1.0)
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
        if len(tracks) <= 8:
            ax.legend(fontsize=7, ncol=2)
        plots.append({"alt": title, "src": _png(fig)})
    return plots


def reid_plots(report: RunReport) -> list[dict]:
    reid = report.reidentification
    if reid is None or not reid.before:
        return []
    fig = _figure(7.0, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    names = [r.features for r in reid.before]
    x = np.arange(len(names))
    after = {r.features: r for r in reid.after}
    ax.bar(x - 0.2, [r.top1 if r.top1 is not None else np.nan for r in reid.before], 0.4, label="top-1, as released", color="#b85450")
    ax.bar(x + 0.2, [after[n].top1 if n in after and after[n].top1 is not None else np.nan for n in names], 0.4, label=f"top-1, {reid.mitigation}", color="#6c8ebf")
    ax.scatter(x, [r.chance if r.chance is not None else np.nan for r in reid.before], color="black", zorder=3, label="chance")
    ax.set_xticks(x, names)
    ax.set_ylim(0, 1)
    ax.set_ylabel("share of probes re-identified")
    ax.set_title("Linkage attack across clips")
    ax.legend(fontsize=8)
    return [{"alt": "re-identification", "src": _png(fig)}]


def thumbnail_urls(frames: Sequence[np.ndarray], height_px: int = 150) -> list[str]:
    """Data URLs of mesh-video frames, shrunk to ``height_px``."""
    from anonymizer.audit.adapters.base import encode_jpeg

    out = []
    for frame in frames:
        side = max(1, round(height_px * max(frame.shape[:2]) / frame.shape[0]))
        out.append("data:image/jpeg;base64," + base64.b64encode(encode_jpeg(frame, side)).decode("ascii"))
    return out


def _fmt(value) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def render_html(report: RunReport, thumbnails: dict[str, list[np.ndarray]]) -> str:
    """The whole report as one HTML document (``thumbnails``: clip id -> mesh-video frames)."""
    import jinja2

    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    template = env.from_string(_TEMPLATE)
    plots = {"action": action_plots(report), "kinematics": kinematic_plots(report), "reid": reid_plots(report)}
    thumbs = [(clip_id, thumbnail_urls(frames)) for clip_id, frames in sorted(thumbnails.items())]
    action = report.action_preservation
    scenarios = [(_SCENARIO_LABELS[s].replace("\n", " "), action.overall.scenarios.get(s)) for s in Scenario] if action else []
    images = sum(len(p) for p in plots.values()) + sum(len(t) for _, t in thumbs)
    decision = "PASS" if report.passed else ("INCOMPLETE" if not report.complete else "FAIL")
    return template.render(
        report=report,
        action=action,
        reid=report.reidentification,
        scenarios=scenarios,
        plots=plots,
        thumbnails=thumbs,
        images_expected=images,
        decision=decision,
        fmt=_fmt,
    )
