"""The demo's mission report: report.html with the flown path and coverage plots (PNG), the
confirmed persons' crops, and the record's detections, events and track as JSON."""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from sar_app.demo_monitor import MissionObservations
from sar_app.demo_scoring import MATCH_RADIUS_M


def write_report(rec: MissionObservations, summary: dict, out_dir: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    # every frame detection's ground point (stamp, x, y, score): what the detector saw
    (out_dir / "detections.json").write_text(json.dumps(
        [[round(v, 3) for v in d] for d in rec.detection_points]))
    # the mission's event log (sim time stamp, source, level, text)
    (out_dir / "events.json").write_text(json.dumps(
        [[round(e.stamp, 3), e.source, e.level, e.text] for e in rec.events]))
    # the flown path (truth at 10 Hz): stamp, x, y, z per vehicle
    (out_dir / "track.json").write_text(json.dumps(
        {v: [[round(c, 3) for c in row] for row in tr] for v, tr in rec.truth.items()}))
    fig, ax = plt.subplots(figsize=(8, 6.5))
    for v, plan in sorted(rec.plans.items()):
        if plan.area:
            a = np.array(plan.area)
            ax.fill(a[:, 0], a[:, 1], alpha=0.08, color="tab:blue")
            ax.plot(a[:, 0], a[:, 1], color="tab:blue", lw=1)
        if plan.path:
            p = np.array(plan.path)
            ax.plot(p[:, 0], p[:, 1], ":", lw=0.6, color="grey")
    for v, tr in sorted(rec.truth.items()):
        t = np.array(tr)
        ax.plot(t[:, 1], t[:, 2], lw=1.2, label=f"{v} flown")
    if rec.world:
        w = np.array(rec.world.persons or np.zeros((0, 3)))
        if len(w):
            ax.scatter(w[:, 0], w[:, 1], marker="*", s=160, c="red", label="person (truth)",
                       zorder=5)
            for x, y in w[:, :2]:
                ax.add_patch(plt.Circle((x, y), MATCH_RADIUS_M, fill=False, color="red", lw=0.6))
    if rec.persons:
        f = np.array([p.world_pos[:2] for p in rec.persons.values()])
        ax.scatter(f[:, 0], f[:, 1], marker="x", s=80, c="black", label="confirmed", zorder=6)
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("flown path over the search area")
    fig.tight_layout()
    fig.savefig(out_dir / "path.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3))
    if rec.coverage_t:
        c = np.array(sorted(rec.coverage_t))
        ax.plot(c[:, 0], 100 * c[:, 1])
    ax.set_xlabel("sim time [s]")
    ax.set_ylabel("area covered [%]")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "coverage.png", dpi=110)
    plt.close(fig)

    crops = []
    for i, (pid, p) in enumerate(sorted(rec.persons.items())):
        if p.crop_jpeg:
            name = f"person_{i}.jpg"
            (out_dir / name).write_bytes(p.crop_jpeg)
            crops.append((pid, p, name))

    rows = "".join(
        f"<tr><td>{i}</td><td>{pp['truth_xy']}</td><td>{'yes' if pp['found'] else '<b>NO</b>'}</td>"
        f"<td>{pp['reported_xy'] or '-'}</td><td>{pp['error_m'] if pp['error_m'] is not None else '-'}</td>"
        f"<td>{pp['time_to_find_s'] if pp['time_to_find_s'] is not None else '-'}</td></tr>"
        for i, pp in enumerate(summary["per_person"]))
    crop_html = "".join(
        f"<figure><img src='{name}' height=120><figcaption>{html.escape(pid)}: "
        f"({p.world_pos[0]:.1f}, {p.world_pos[1]:.1f}) m, lat {p.lat:.6f} lon {p.lon:.6f}, "
        f"score {p.score:.2f}, {p.n_detections} detections / {p.n_frames} frames</figcaption></figure>"
        for pid, p, name in crops)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>SAR mission report</title>
<style>body{{font-family:sans-serif;max-width:960px;margin:2em auto}}td,th{{padding:2px 8px;border-bottom:1px solid #ddd}}
figure{{display:inline-block;margin:4px}}.ok{{color:green}}.bad{{color:#b00}}</style></head><body>
<h1>SAR mission report</h1>
<p class="{'ok' if summary['success'] else 'bad'}"><b>{summary['found']} of {summary['persons']} persons found
within {MATCH_RADIUS_M:g} m</b>; confirmed false alarms: {summary['false_alarms']};
candidates not verified by inspection: {len(summary.get('unverified_candidates', []))};
vehicles: {summary['vehicles']}; seed {summary['seed']}; speed x{summary['speed']:g};
mission sim time {summary['mission_time_s']} s, wall {summary['wall_s']} s.</p>
<p>Coverage {summary['coverage_pct']} %; tracking RMSE (x, y, z) {summary['rmse_m']} m
(true position against the reference while tracking); per-frame detections heard: {summary['detections']}.</p>
<h2>Persons</h2><table><tr><th>#</th><th>truth (E, N) m</th><th>found</th><th>reported</th>
<th>error m</th><th>time to find s</th></tr>{rows}</table>
<h2>Flown path</h2><img src="path.png" width=760>
<h2>Coverage</h2><img src="coverage.png" width=640>
<h2>Confirmed persons</h2>{crop_html or '<p>none</p>'}
<h2>Summary (JSON)</h2><pre>{html.escape(json.dumps(summary, indent=1))}</pre>
</body></html>"""
    path = out_dir / "report.html"
    path.write_text(page)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return path
