"""The static HTML report: ``index.html`` plus the images it shows, in one
folder that opens in a browser without a server (images by relative path).

First how to open the scene in the interactive viewer (``fpgs-flow view``,
the exact command) with a still of the viewer's opening view. Per style:
the reference images, a grid of test views (original render, FPGS
stylisation, 2D per-frame baseline, palette ground truth when the dataset
has it), similarity / warp-error heatmaps, and the metrics tables;
then the stage timings and which encoders and weights every stage used, from
the recorded facts of the tasks the report was built from (plain dicts: the
caller reads them, nothing here knows where they are kept). The page carries a small script that marks, in the DOM,
whether every image loaded (``<body data-images-ok=... data-images-failed=...>``),
so that a headless browser can check it and a user sees a warning.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

PROVENANCE_KEYS = ("encoder", "weights", "mlp_vgg", "decoder", "autoencoder", "semantic", "style_encoder", "backend", "precision")


@dataclass
class ViewImages:
    view_id: str
    columns: dict[str, Path | None]  # column title -> image file (None: absent)


@dataclass
class StyleSection:
    style: str
    references: list[Path] = field(default_factory=list)
    views: list[ViewImages] = field(default_factory=list)
    heatmaps: list[tuple[str, Path]] = field(default_factory=list)  # (caption, file)
    metrics: dict[str, Any] = field(default_factory=dict)  # one style's summary from evaluate_style


@dataclass
class ViewerSection:
    """How to open the results in ``fpgs-flow view``, and a still of its opening view."""

    command: str  # exact, e.g. "fpgs-flow view pipeline.yaml"
    still: Path | None = None  # an image of the opening view (None: no scene to render)
    caption: str = ""


#: task id -> the facts recorded when the task's artifact was built:
#: {"stage", "seconds", "started", "finished", "host", "record": {...}},
#: and "memory": {"peak_rss_bytes", ...} where the task recorded it
TaskFacts = Mapping[str, Mapping[str, Any]]


def _number(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def stage_timings(tasks: TaskFacts | None) -> list[dict[str, Any]]:
    """Per stage: tasks, seconds (sum and max over partitions), the largest
    peak resident memory of a task (bytes; None when none recorded one), the
    hosts that built them and when the newest finished (epoch seconds or None)."""
    acc: dict[str, dict[str, Any]] = {}
    for tid, t in (tasks or {}).items():
        name = t.get("stage") or tid.split("[")[0]
        e = acc.setdefault(name, {"stage": name, "tasks": 0, "seconds": 0.0, "max_seconds": 0.0, "max_peak_rss": None,
                                  "hosts": [], "finished": None})
        e["tasks"] += 1
        s = _number(t.get("seconds"))
        if s is not None:
            e["seconds"] += s
            e["max_seconds"] = max(e["max_seconds"], s)
        peak = _number((t.get("memory") or {}).get("peak_rss_bytes"))
        if peak is not None:
            e["max_peak_rss"] = max(e["max_peak_rss"] or 0.0, peak)
        if t.get("host") and t["host"] not in e["hosts"]:
            e["hosts"] = sorted([*e["hosts"], str(t["host"])])
        f = _number(t.get("finished"))
        if f is not None and (e["finished"] is None or f > e["finished"]):
            e["finished"] = f
    return sorted(acc.values(), key=lambda e: (-e["seconds"], e["stage"]))


def provenance(tasks: TaskFacts | None) -> list[dict[str, Any]]:
    """Encoders and weights each task used: the facts its stage recorded
    whose names mention an encoder or weights."""
    out = []
    for tid, t in sorted((tasks or {}).items()):
        facts = {k: v for k, v in (t.get("record") or {}).items() if any(p in k for p in PROVENANCE_KEYS)}
        if facts:
            out.append({"task": tid, "facts": facts})
    return out


def _when(epoch: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M", time.localtime(epoch)) if epoch is not None else "–"


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not np.isfinite(v):
            return "–"
        return f"{v:.4f}" if abs(v) < 100 else f"{v:.1f}"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items())
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def consistency_table(cons: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Rows: pair setting (correspondence, baseline); columns: methods + ratio."""
    methods = [m for m in ("original", "fpgs", "baseline2d") if any(m in c for c in cons.values())]
    head = ["pairs (correspondence, offset)", "count", "valid px"] + [f"RMSE {m}" for m in methods] + ["FPGS / 2D"]
    rows = []
    for key, c in cons.items():
        rows.append([key, _fmt(c.get("pairs")), _fmt(c.get("valid_fraction"))] + [_fmt(c.get(m)) for m in methods]
                    + [_fmt(c.get("ratio_fpgs_to_baseline"))])
    return head, rows


def ground_truth_table(tv: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    metrics = ["psnr_gt", "ssim_gt", "content_edge_ssim"]
    head = ["method"] + ["PSNR vs palette GT (dB)", "SSIM vs palette GT", "content: edge SSIM vs original"]
    rows = [[m] + [_fmt(tv[m].get(k)) for k in metrics] for m in ("original", "fpgs", "baseline2d") if isinstance(tv.get(m), dict)]
    return head, rows


def style_fidelity_table(sf: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["method", "sliced W1 in Lab (all)", "mean/std dist. in Lab", "sliced W1 per region"]
    rows = [[m, _fmt(sf[m].get("swd_lab")), _fmt(sf[m].get("meanstd_lab")), _fmt(sf[m].get("region_swd_lab"))]
            for m in ("original", "fpgs", "baseline2d") if isinstance(sf.get(m), dict)]
    return head, rows


TEMPLATE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{{ title }}</title>
<style>
body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1400px}
h1{margin-bottom:4px} .sub{color:#666;margin-top:0}
table{border-collapse:collapse;margin:8px 0 18px} td,th{border:1px solid #ccc;padding:4px 8px;font-size:14px;text-align:right}
th{background:#f2f2f2} td:first-child,th:first-child{text-align:left}
.grid{display:grid;gap:6px;align-items:start} .grid figure{margin:0} .grid img{width:100%;image-rendering:auto;border:1px solid #ddd}
figcaption{font-size:12px;color:#555} .refs img{height:140px;margin-right:6px;border:1px solid #ddd}
.heat img{height:160px;margin-right:8px} .ok{color:#1a7f37} .bad{color:#c62828}
#img-warning{display:none;background:#fde7e7;padding:8px;border:1px solid #c62828}
section{border-top:2px solid #eee;padding-top:8px;margin-top:18px}
</style></head>
<body>
<h1>{{ title }}</h1>
<p class="sub">inputs as of {{ generated }} · {{ n_tasks }} upstream tasks</p>
<div id="img-warning">Some images of this report did not load.</div>
{% if headline %}<h2>Summary</h2><table><tr>{% for h in headline.head %}<th>{{ h }}</th>{% endfor %}</tr>
{% for r in headline.rows %}<tr>{% for c in r %}<td>{{ c }}</td>{% endfor %}</tr>{% endfor %}</table>{% endif %}
{% if viewer %}<section id="view-in-3d"><h2>View in 3D</h2>
<p>Fly through the original and stylised scenes in the browser: from the project folder (the pipeline file's folder), run</p>
<pre><code id="viewer-command">{{ viewer.command }}</code></pre>
<p class="sub">It prints the address to open (127.0.0.1 unless told otherwise).</p>
{% if viewer.still %}<figure style="margin:0"><img src="{{ viewer.still }}" alt="viewer opening view" style="max-width:960px;width:100%;border:1px solid #ddd"><figcaption>{{ viewer.caption }}</figcaption></figure>{% endif %}
</section>{% endif %}
{% for s in styles %}
<section id="style-{{ s.style }}"><h2>Style: {{ s.style }}</h2>
{% if s.references %}<h3>Reference images</h3><div class="refs">{% for r in s.references %}<img src="{{ r }}" alt="reference {{ loop.index }}">{% endfor %}</div>{% endif %}
{% if s.views %}<h3>Test views</h3>
<div class="grid" style="grid-template-columns:repeat({{ s.columns|length }},1fr)">
{% for c in s.columns %}<div><b>{{ c }}</b></div>{% endfor %}
{% for v in s.views %}{% for c in s.columns %}<figure>{% if v.columns[c] %}<img src="{{ v.columns[c] }}" alt="{{ c }} {{ v.view_id }}">{% else %}<figcaption>–</figcaption>{% endif %}{% if loop.first %}<figcaption>{{ v.view_id }}</figcaption>{% endif %}</figure>{% endfor %}{% endfor %}
</div>{% endif %}
{% if s.heatmaps %}<h3>Heatmaps</h3><div class="heat">{% for cap, f in s.heatmaps %}<figure style="display:inline-block;margin:0 8px 0 0"><img src="{{ f }}" alt="{{ cap }}"><figcaption>{{ cap }}</figcaption></figure>{% endfor %}</div>{% endif %}
{% for t in s.tables %}<h3>{{ t.title }}</h3><table><tr>{% for h in t.head %}<th>{{ h }}</th>{% endfor %}</tr>
{% for r in t.rows %}<tr>{% for c in r %}<td>{{ c }}</td>{% endfor %}</tr>{% endfor %}</table>{% if t.note %}<p class="sub">{{ t.note }}</p>{% endif %}{% endfor %}
</section>{% endfor %}
{% if semantic %}<section><h2>Semantic accuracy (lifted field vs. label maps)</h2><table><tr><th>pixel accuracy</th><th>mean IoU</th><th>views</th></tr>
<tr><td>{{ semantic.pixel_accuracy }}</td><td>{{ semantic.miou }}</td><td>{{ semantic.views }}</td></tr></table></section>{% endif %}
<section><h2>Stage timings</h2>{% if timings %}<table><tr><th>stage</th><th>tasks</th><th>seconds (sum)</th><th>seconds (max task)</th><th>peak RSS MB (max task)</th><th>finished (newest)</th><th>host</th></tr>
{% for t in timings %}<tr><td>{{ t.stage }}</td><td>{{ t.tasks }}</td><td>{{ t.seconds }}</td><td>{{ t.max_seconds }}</td><td>{{ t.max_peak_rss }}</td><td>{{ t.finished }}</td><td>{{ t.hosts }}</td></tr>{% endfor %}</table>
<p class="sub">Seconds each artifact took when it was built (a cached one keeps the time of the run that built it); peak RSS: the resident memory of the process that ran the task, sampled while it ran.</p>
{% else %}<p>No task facts were available.</p>{% endif %}</section>
<section><h2>Encoders and weights used</h2>{% if provenance %}<table><tr><th>task</th><th>facts</th></tr>
{% for p in provenance %}<tr><td>{{ p.task }}</td><td style="text-align:left">{{ p.facts }}</td></tr>{% endfor %}</table>
{% else %}<p>No encoder or weight facts were recorded.</p>{% endif %}</section>
<script>
window.addEventListener('load', function () {
  var imgs = document.getElementsByTagName('img'), ok = 0, bad = [];
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; else bad.push(imgs[i].getAttribute('src'));
  }
  document.body.setAttribute('data-images-ok', String(ok));
  document.body.setAttribute('data-images-failed', bad.join('|'));
  document.body.setAttribute('data-images-checked', 'yes');
  if (bad.length) document.getElementById('img-warning').style.display = 'block';
});
</script>
</body></html>
"""


def _copy(src: Path, dest_dir: Path, name: str, root: Path) -> str:
    """Copy an image into the report; return its path relative to the report folder."""
    src = Path(src)
    if not src.is_file():
        raise FileNotFoundError(f"report image not found: {src}")
    dest_dir.mkdir(parents=True, exist_ok=True)
    dest = dest_dir / (name + src.suffix.lower())
    shutil.copyfile(src, dest)
    return dest.relative_to(root).as_posix()


def build_report(
    out_dir: str | Path,
    sections: Sequence[StyleSection],
    *,
    title: str = "fpgs-flow report",
    tasks: TaskFacts | None = None,
    semantic: Mapping[str, Any] | None = None,
    generated: str | None = None,
    viewer: ViewerSection | None = None,
) -> Path:
    """Write ``out_dir/index.html`` and ``out_dir/images/`` (copies of every
    image shown); returns the index path. ``tasks`` (task id -> recorded
    facts) feed the timings and provenance tables; ``generated`` defaults to
    when the newest of them finished, so the same inputs give the same page.
    ``viewer`` adds the "View in 3D" section (its still copied in too)."""
    import jinja2

    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    styles = []
    head_rows = []
    for s in sections:
        img_dir = root / "images" / s.style
        refs = [_copy(p, img_dir, f"reference_{i:02d}", root) for i, p in enumerate(s.references)]
        cols: list[str] = []
        for v in s.views:
            cols += [c for c in v.columns if c not in cols]
        views = []
        for v in s.views:
            views.append({"view_id": v.view_id, "columns": {
                c: (_copy(v.columns[c], img_dir, f"{v.view_id}_{c.replace(' ', '_').replace('/', '_')}", root)
                    if v.columns.get(c) is not None else None) for c in cols}})
        heat = [(cap, _copy(f, img_dir, f"heatmap_{i:02d}", root)) for i, (cap, f) in enumerate(s.heatmaps)]
        tables = []
        m = s.metrics or {}
        if m.get("consistency"):
            h, r = consistency_table(m["consistency"])
            tables.append({"title": "Multi-view consistency: warp error (RMSE, lower is better)", "head": h, "rows": r,
                           "note": "Correspondences and occlusion masks from the original scene's renders (depth + poses, "
                                   "or DIS optical flow with a forward-backward check)."})
            for key, c in m["consistency"].items():
                head_rows.append([s.style, key, _fmt(c.get("fpgs")), _fmt(c.get("baseline2d")),
                                  _fmt(c.get("ratio_fpgs_to_baseline"))])
        if m.get("test_views"):
            h, r = ground_truth_table(m["test_views"])
            closer = m["test_views"].get("fpgs_closer_to_gt_than_original")
            note = (f"FPGS closer to the palette ground truth than the original render in {closer['closer']} of "
                    f"{closer['views']} views." if closer else "No palette ground truth for this dataset.")
            tables.append({"title": "Fidelity and content preservation (test views)", "head": h, "rows": r, "note": note})
        if m.get("style_fidelity") and "skipped" not in m["style_fidelity"]:
            h, r = style_fidelity_table(m["style_fidelity"])
            tables.append({"title": "Style fidelity: colour distance to the references (lower is better)", "head": h,
                           "rows": r, "note": "per semantic region: " + _fmt(m["style_fidelity"].get("per_region"))})
        styles.append({"style": s.style, "references": refs, "columns": cols, "views": views, "heatmaps": heat,
                       "tables": tables})
    per_stage = stage_timings(tasks)
    newest = max((t["finished"] for t in per_stage if t["finished"] is not None), default=None)
    timings = [{**t, "seconds": f"{t['seconds']:.2f}", "max_seconds": f"{t['max_seconds']:.2f}",
                "max_peak_rss": "–" if t["max_peak_rss"] is None else f"{t['max_peak_rss'] / 1e6:.0f}",
                "finished": _when(t["finished"]), "hosts": ", ".join(t["hosts"]) or "–"} for t in per_stage]
    headline = {"head": ["style", "pairs", "RMSE FPGS", "RMSE 2D baseline", "FPGS / 2D"], "rows": head_rows} if head_rows else None
    sem = None
    if semantic and "skipped" not in semantic:
        sem = {"pixel_accuracy": _fmt(semantic.get("pixel_accuracy")), "miou": _fmt(semantic.get("miou")),
               "views": semantic.get("views")}
    view = None
    if viewer is not None:
        still = _copy(viewer.still, root / "images", "viewer_still", root) if viewer.still is not None else None
        view = {"command": viewer.command, "still": still, "caption": viewer.caption}
    env = jinja2.Environment(autoescape=jinja2.select_autoescape(default=True, default_for_string=True))
    html = env.from_string(TEMPLATE).render(
        title=title, generated=generated or _when(newest), n_tasks=len(tasks or {}),
        styles=styles, timings=timings, headline=headline, semantic=sem, viewer=view,
        provenance=[{"task": p["task"], "facts": _fmt(p["facts"])} for p in provenance(tasks)])
    index = root / "index.html"
    index.write_text(html, encoding="utf-8")
    return index
