"""Figures and the self-contained HTML report of ``finepose demo`` (seed 000 Figs. 9-13).

Everything is drawn from the ``results.json`` dictionary, so a report can be rebuilt from
a saved file: ``write_demo_report(json.load(open("results.json")), "out/")``.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from ..utils import atomic_write
from ._html import head as page_head
from ._html import img_tag as _img
from ._html import pyplot as _plt

__all__ = ["write_demo_figures", "write_demo_report"]

_COLORS = {"open_loop": "#999999", "paper": "#d95f02", "finepose": "#1b9e77"}
_LABELS = {"open_loop": "open loop", "paper": "paper (Eq. 3)", "finepose": "finepose"}


def _cube(results, controller, edge):
    for c in results["controllers"].get(controller, {}).get("cubes", []):
        if abs(c["edge_mm"] - edge) < 1e-9:
            return c
    return None


def _fig9(plt, results, path):
    """Measured translational error after the initial move and after each correction (Fig. 9)."""
    edges = [c["edge_mm"] for c in results["controllers"]["paper"]["cubes"]]
    fig, axes = plt.subplots(len(edges), 2, figsize=(10, 2.4 * len(edges)), sharex=True, squeeze=False)
    bins = np.linspace(0, 150, 31)
    for row, edge in enumerate(edges):
        for col, ctrl in enumerate(("paper", "finepose")):
            ax = axes[row, col]
            cube = _cube(results, ctrl, edge)
            initial = [p["step_errors_um"][0] for p in cube["points"] if p["step_errors_um"]]
            first = [p["step_errors_um"][1] for p in cube["points"] if len(p["step_errors_um"]) > 1]
            later = [v for p in cube["points"] for v in p["step_errors_um"][2:]]
            ax.hist([np.clip(initial, 0, 149), np.clip(first, 0, 149), np.clip(later, 0, 149)], bins=bins,
                    color=["#e41a1c", "#4daf4a", "#ffbf00"], label=["initial move", "1st correction", "later steps or re-measurements"],
                    stacked=True)
            ax.axvline(50, color="k", lw=0.8, ls="--")
            ax.set_title(f"{_LABELS[ctrl]}, {edge:.0f} mm cube", fontsize=9)
            ax.set_ylabel("count")
    axes[-1, 0].set_xlabel("measured translational error [µm]")
    axes[-1, 1].set_xlabel("measured translational error [µm]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Motion error after each step, as the cameras measured it (cf. seed 000 Fig. 9)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _box(plt, data, labels, colors, ylabel, title, path, threshold=None):
    fig, ax = plt.subplots(figsize=(7, 4))
    bp = ax.boxplot(data, patch_artist=True, whis=(0, 100))
    ax.set_xticks(range(1, len(labels) + 1), labels)
    for patch, c in zip(bp["boxes"], colors):
        patch.set_facecolor(c)
        patch.set_alpha(0.6)
    for i, d in enumerate(data, start=1):
        ax.hlines(np.mean(d), i - 0.3, i + 0.3, colors="r", lw=1.5)
    if threshold is not None:
        ax.axhline(threshold, color="k", ls="--", lw=0.8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig10(plt, results, path):
    cube = _cube(results, "finepose", 10.0) or results["controllers"]["finepose"]["cubes"][0]
    D = np.array(cube["distance_deviation_um"])
    fig, ax = plt.subplots(figsize=(6, 5))
    lim = max(np.abs(D).max(), 1.0)
    im = ax.imshow(D, cmap="coolwarm", vmin=-lim, vmax=lim)
    for i in range(D.shape[0]):
        for j in range(D.shape[1]):
            if i != j:
                ax.text(j, i, f"{D[i, j]:.0f}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(D.shape[0]))
    ax.set_yticks(range(D.shape[0]))
    ax.set_xlabel("point")
    ax.set_ylabel("point")
    fig.colorbar(im, ax=ax, label="laser-tracker distance − nominal [µm]")
    ax.set_title(f"Distance deviations, {cube['edge_mm']:.0f} mm cube, finepose (cf. Fig. 10)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _scene3d(plt, results, path):
    g = results.get("geometry")
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    if g:
        R = np.array(g["robot_points_mm"])
        ax.plot(R[:, 0], R[:, 1], R[:, 2], "-o", color="#555555", lw=3, ms=4, label="robot")
        M = np.array(g["markers_mm"])
        ax.scatter(M[:, 0], M[:, 1], M[:, 2], s=6, color="#1b9e77", label="markers")
        for cam in g["cameras"]:
            c, a = np.array(cam["centre_mm"]), np.array(cam["axis"])
            ax.scatter(*c, color="#7570b3", marker="s")
            ax.plot(*np.column_stack([c, c + 250 * a]), color="#7570b3", lw=1)
            ax.text(*c, cam["name"], fontsize=7)
        t = np.array(g["laser_tracker_mm"])
        ax.scatter(*t, color="#e7298a", marker="^", s=40, label="laser tracker")
        w = np.array(g["workspace_centre_mm"])
        ax.scatter(*w, color="r", marker="x", s=40, label="gauge volume")
        pts = np.vstack([R, M, [cam["centre_mm"] for cam in g["cameras"]], t[None]])
        mid, span = pts.mean(axis=0), (pts.max(axis=0) - pts.min(axis=0)).max() / 2
        ax.set_xlim(mid[0] - span, mid[0] + span)
        ax.set_ylim(mid[1] - span, mid[1] + span)
        ax.set_zlim(mid[2] - span, mid[2] + span)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"The twin: {results.get('rig')} rig, robot base frame", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_demo_figures(results: dict, directory) -> dict:
    """Write the demo's PNG figures into ``directory``; returns ``{name: path}``."""
    plt = _plt()
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    ctrls = [c for c in ("open_loop", "paper", "finepose") if c in results["controllers"]]
    figs = {}
    figs["fig09_step_errors"] = out / "fig09_step_errors.png"
    _fig9(plt, results, figs["fig09_step_errors"])
    figs["fig10_distance_deviations"] = out / "fig10_distance_deviations.png"
    _fig10(plt, results, figs["fig10_distance_deviations"])
    c10 = [_cube(results, c, 10.0) for c in ctrls]
    if all(c10):
        figs["fig11_translation_10mm"] = out / "fig11_translation_10mm.png"
        _box(plt, [[max(p["error_um"], 0.1) for p in c["points"]] for c in c10], [_LABELS[c] for c in ctrls],
             [_COLORS[c] for c in ctrls], "true translational error [µm]",
             "10 mm cube: translational accuracy (red: mean; cf. Fig. 11)", figs["fig11_translation_10mm"], 50)
        figs["fig12_rotation_10mm"] = out / "fig12_rotation_10mm.png"
        _box(plt, [[max(p["angle_error_deg"], 1e-5) for p in c["points"]] for c in c10],
             [_LABELS[c] for c in ctrls], [_COLORS[c] for c in ctrls], "true rotational error [deg]",
             "10 mm cube: rotational accuracy (red: mean; cf. Fig. 12)", figs["fig12_rotation_10mm"], 0.05)
    data, labels, colors = [], [], []
    for c in ("paper", "finepose"):
        for cube in results["controllers"][c]["cubes"]:
            data.append([max(p["error_um"], 0.1) for p in cube["points"]])
            labels.append(f"{cube['edge_mm']:.0f} mm\n{_LABELS[c]}")
            colors.append(_COLORS[c])
    figs["fig13_translation_by_cube"] = out / "fig13_translation_by_cube.png"
    _box(plt, data, labels, colors, "true translational error [µm]",
         "Translational accuracy by cube size (red: mean; cf. Fig. 13)", figs["fig13_translation_by_cube"], 50)
    figs["scene_3d"] = out / "scene_3d.png"
    _scene3d(plt, results, figs["scene_3d"])
    return figs


def summary_rows(results: dict) -> list[dict]:
    """One row per controller and cube: the numbers of the summary table."""
    rows = []
    for ctrl, d in results["controllers"].items():
        for cube in d["cubes"]:
            steps = [p["steps"] for p in cube["points"]]
            rows.append({
                "controller": ctrl,
                "edge_mm": cube["edge_mm"],
                "mean_error_um": cube["mean_error_um"],
                "max_error_um": cube["max_error_um"],
                "mean_angle_error_deg": cube["mean_angle_error_deg"],
                "max_angle_error_deg": max(p["angle_error_deg"] for p in cube["points"]),
                "converged_fraction": cube["converged_fraction"],
                "within_one_correction": float(np.mean([p["converged"] and p["steps"] <= 1 for p in cube["points"]])),
                "max_steps": int(max(steps)),
                "mean_tracker_error_um": float(np.mean([p["tracker_error_um"] for p in cube["points"]])),
            })
    return rows


def write_demo_report(results: dict, directory, figures: dict | None = None) -> Path:
    """Write ``report.html`` (self-contained: figures embedded) into ``directory``; returns its path."""
    out = Path(directory)
    figs = figures if figures is not None else write_demo_figures(results, out)
    e = html.escape
    rows = summary_rows(results)
    head = ("<tr><th>controller</th><th>cube mm</th><th>mean µm</th><th>max µm</th><th>mean deg</th>"
            "<th>max deg</th><th>converged</th><th>≤1 correction</th><th>max steps</th><th>laser tracker µm</th></tr>")
    body = "".join(
        f"<tr><td>{e(_LABELS[r['controller']])}</td><td>{r['edge_mm']:.0f}</td><td>{r['mean_error_um']:.1f}</td>"
        f"<td>{r['max_error_um']:.1f}</td><td>{r['mean_angle_error_deg']:.4f}</td><td>{r['max_angle_error_deg']:.4f}</td>"
        f"<td>{100 * r['converged_fraction']:.0f} %</td><td>{100 * r['within_one_correction']:.0f} %</td>"
        f"<td>{r['max_steps']}</td><td>{r['mean_tracker_error_um']:.1f}</td></tr>"
        for r in rows
    )
    iso = results.get("iso9283", {})
    iso_rows = "".join(
        f"<tr><td>{e(_LABELS.get(k, k))}</td><td>{v['AP_um']:.1f}</td><td>{v['RP_um']:.1f}</td>"
        f"<td>{v['RP_laser_tracker_um']:.1f}</td></tr>" for k, v in iso.items()
    )
    cal = results.get("calibration", {})
    cal_txt = ", ".join(f"{e(k)} = {v:.3g}" for k, v in cal.items() if isinstance(v, (int, float)))
    sections = "".join(f"<h3>{e(name)}</h3>{_img(p)}" for name, p in figs.items())
    page = page_head("finepose demo report", width_px=1000, cell_padding="3px 8px") + f"""<h1>finepose demo</h1>
<p>finepose {e(str(results.get('finepose_version')))}, scene {e(str(results.get('scene')))},
rig {e(str(results.get('rig')))}, seed {results.get('seed')}{' (quick)' if results.get('quick') else ''}.
True errors come from the twin's ground truth; the laser-tracker column is what the simulated tracker
reports (its readings best-fitted onto the nominal cube).</p>
<h2>Cube test (seed 000 §3.2)</h2><table>{head}{body}</table>
<h2>ISO 9283 (worst of P1-P5)</h2><table><tr><th>controller</th><th>AP_P µm</th><th>RP_l µm</th>
<th>RP_l laser tracker µm</th></tr>{iso_rows}</table>
<h2>Calibration in the twin</h2><p>{cal_txt}</p>
<h2>Figures</h2>{sections}
</body></html>"""
    path = out / "report.html"
    atomic_write(path, page)
    return path
