"""A one-page HTML report of a scan-to-model run: its pictures and the numbers it measured
about itself."""

from __future__ import annotations

import html
from pathlib import Path

from ..whole_file import whole_file


def _row(name: str, value: str, target: str = "", ok: bool | None = None) -> str:
    mark = "" if ok is None else (" ✓" if ok else " ✗")
    return (
        f"<tr><td>{html.escape(name)}</td><td>{html.escape(value)}</td>"
        f"<td>{html.escape(target)}{mark}</td></tr>"
    )


def write_report(path: str | Path, summary: dict) -> None:
    """Write the report, whole or not at all (:func:`~slscan.whole_file.whole_file`);
    pictures are linked by their paths relative to the report."""
    path = Path(path)
    a = summary["accuracy_mm"]
    t = summary["targets"]
    reg = summary["registration"]
    m = summary["model"]
    rows = [
        _row(
            "model to truth and back: mean",
            f"{a['mean']:.4f} mm",
            f"≤ {t['mean']} mm",
            a["mean"] <= t["mean"],
        ),
        _row(
            "… 95th percentile",
            f"{a['p95']:.4f} mm",
            f"≤ {t['p95']} mm",
            a["p95"] <= t["p95"],
        ),
        _row(
            "model → true mesh: mean / 95th pct",
            f"{a['to_truth_mean']:.4f} / {a['to_truth_p95']:.4f} mm",
        ),
        _row(
            "seen true surface → model: mean / 95th pct",
            f"{a['from_truth_mean']:.4f} / {a['from_truth_p95']:.4f} mm",
        ),
        _row(
            f"seen true surface within {a['cover_distance']} mm of the model",
            f"{100 * a['coverage']:.2f} %",
            f"≥ {100 * t['coverage']:.0f} %",
            a["coverage"] >= t["coverage"],
        ),
        _row(
            "registration (no true poses): worst view",
            f"{reg['max_rotation_error_deg']:.4f}° / {reg['max_translation_error_mm']:.4f} mm",
            f"from {reg['started_from']}; {reg['edges_kept']} of {reg['pairs']} pairs kept",
        ),
        _row(
            "model",
            f"{m['vertices']} vertices, {m['faces']} faces",
            f"{m['holes']} holes; {m['pieces_removed']} small pieces removed",
        ),
    ]
    timing = ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in summary["timings_s"].items())
    pictures = summary["pictures"]
    captions = {
        "captures": "Captured frames of view 0 (phase-shift and Gray-code patterns)",
        "decoded_u": "Decoded projector columns, view 0",
        "decoded_v": "Decoded projector rows, view 0",
        "range_maps": "Every view's range map (depth)",
        "model": "The merged model, rendered with the simulator from four sides",
        "model_error": "The model coloured by its distance to the true mesh",
    }
    figures = "\n".join(
        f'<figure><img src="{html.escape(rel)}" alt="{html.escape(key)}">'
        f"<figcaption>{html.escape(captions.get(key, key))}</figcaption></figure>"
        for key, rel in pictures.items()
    )
    verdict = "meets" if summary["meets_targets"] else "DOES NOT meet"
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>slscan demo: scan to model</title>
<style>
body {{ font-family: sans-serif; max-width: 1400px; margin: 2em auto; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
td {{ border-bottom: 1px solid #ddd; padding: 4px 12px; }}
img {{ max-width: 100%; }} figure {{ margin: 1.5em 0; }}
figcaption {{ color: #555; font-size: 90%; }}
</style></head><body>
<h1>slscan demo: the bunny, scanned on a virtual turntable and merged into one model</h1>
<p>{summary["views"]} views through a {summary["camera"]} camera and a
{summary["projector"]} projector, {summary["frames_per_view"]} frames each
({html.escape(summary["codec"])}); Mitsuba {html.escape(summary["mitsuba_variant"])};
merged by {html.escape(summary["method"])} with {summary["voxel_mm"]:.3f} mm voxels.
This model <b>{verdict}</b> the accuracy targets below, measured in this run against the
simulator's exact mesh.</p>
<table><tr><td><b>measure</b></td><td><b>this run</b></td><td><b>target / note</b></td></tr>
{"".join(rows)}
</table>
<p>Time: {html.escape(timing)}.</p>
{figures}
</body></html>
"""
    with whole_file(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
