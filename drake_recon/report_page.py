"""``DIR/report.html``: one self-contained page (pictures embedded) with the run's figures and
the paper's gallery row per part: input, interactability, segmentation, completion, mesh error,
and the final model with its axes."""

from __future__ import annotations

import base64
import html
from pathlib import Path

FIGURES = [("A_action", "A_action", "0.41"), ("mIoU_start", "mIoU start", "0.957"), ("mIoU_end", "mIoU end", "0.963"),
           ("A_seg_start", "A_seg start", "0.989"), ("A_seg_end", "A_seg end", "0.990"),
           ("E_comp_cd", "E_comp CD (x1e3)", "0.254"), ("E_comp_emd", "E_comp EMD (x1e2)", "1.583"),
           ("E_recon_cd", "E_recon CD (x1e3)", "0.448"), ("E_recon_emd", "E_recon EMD (x1e2)", "0.999"),
           ("cd_floor", "CD floor (x1e3)", "-"), ("emd_floor", "EMD floor (x1e2)", "-"),
           ("E_mo_dir", "E_mo dir (x1e2)", "2.00"), ("E_mo_pos", "E_mo pos (x1e2)", "1.13"),
           ("E_mo_pos_at_part", "E_mo pos at the part's centre (x1e2)", "-"),
           ("E_range_deg", "opened angle in C1 off the truth, doors and lids (deg)", "-"),
           ("E_range", "opened length in C1 off the truth, drawers (x1e2)", "-"),
           ("interior_coverage", "interior coverage", "-"),
           ("interior_coverage_revealable", "interior coverage, of what an opening reveals", "-"),
           ("interior_coverage_sealed", "interior coverage, of the sealed rest (undersides, closed compartments)", "-"),
           ("interior_revealable_share", "share of the interior an opening reveals", "-"), ("twin_cd", "twin CD, re-simulated (x1e3)", "-"),
           ("registration_mm", "opened-state views off the truth after registration (mm)", "-"),
           ("pull_frame_mm", "the robot's believed frame off the truth at the contact during the pulls (mm)", "-")]
STAGES = ("interactability.png", "segmentation.png", "completion.png", "mesh_error.png")


def _img(path: Path) -> str:
    if not path.is_file():
        return "<td>-</td>"
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<td><img src="data:image/png;base64,{data}" style="width:100%"></td>'


def _fmt(x) -> str:
    return f"{x:.3f}" if isinstance(x, float) else html.escape(str(x))


def write_report_page(out: Path, report: dict) -> Path:
    rows = "".join(f"<tr><td>{label}</td><td>{_fmt(report.get(key))}</td><td>{paper}</td></tr>" for key, label, paper in FIGURES)
    timing = "".join(f"<tr><td>{k}</td><td>{v:.1f}</td></tr>" for k, v in report.get("timing", {}).items())
    gallery = []
    for r in report["iterations"]:
        it = out / f"iter_{r['iteration']}"
        again = f", {r['repeats']} again: merged with its earlier pull" if r.get("repeats") else ""
        if r.get("warning"):
            again += f"; {r['warning']}"
        what = html.escape(f"iteration {r['iteration']}: {r.get('result', '')}{again} (opened in truth: {r.get('opened_part')})")
        gallery.append(f"<tr><th colspan=4 style='text-align:left'>{what}</th></tr><tr>{''.join(_img(it / s) for s in STAGES)}</tr>")
    stop_map = (f"<h2>The map the loop stopped on</h2><table><tr>{_img(out / 'final_map.png')}</tr></table>\n"
                if (out / "final_map.png").is_file() else "")
    n_skipped = report["n_skipped_unreachable"]
    skipped = f", {n_skipped} more skipped (no base pose reaches them)" if n_skipped else ""
    if report["parts_behind_left"]:
        skipped += f"; left closed behind another part: {html.escape(', '.join(report['parts_behind_left']))}"
    page = f"""<!DOCTYPE html><html><head><meta charset="utf-8"><title>drake-recon: {html.escape(report['object'])}</title>
<style>body{{font-family:sans-serif;max-width:1400px;margin:auto}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px;vertical-align:top}}</style></head><body>
<h1>drake-recon reconstruction of {html.escape(report['object'])}</h1>
<p><b>{html.escape(report['note'])}</b>. {report['n_parts_found']} of {report['n_parts_true']} parts found in {report['n_actions']} actions{skipped};
loop ended: {html.escape(report['stop_reason'])}. Twin: <code>twin/twin.sdf</code>, <code>twin/twin.urdf</code>; replay: <a href="replay.html">replay.html</a>.</p>
<table><tr><th>figure</th><th>this run</th><th>paper (Table 1 average)</th></tr>{rows}</table>
<h2>Input and final model</h2><table><tr>{_img(out / 'c0' / 'scan.png')}{_img(out / 'model.png')}</tr></table>
<h2>Per action: interactability, segmentation (predicted | truth), completion, mesh error</h2>
<table style="width:100%">{''.join(gallery)}</table>
{stop_map}<h2>Static body</h2><table><tr>{_img(out / 'body' / 'completion.png')}{_img(out / 'body' / 'mesh_error.png')}</tr></table>
<h2>Time (s)</h2><table>{timing}</table></body></html>
"""
    path = out / "report.html"
    path.write_text(page)
    return path
