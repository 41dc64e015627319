"""Figures and the HTML report of ``finepose demo --directions`` (the multi-direction experiment).

Drawn from the ``results.json`` dictionary alone (key ``directions``), so a report can be rebuilt
from a saved file.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from ..utils import atomic_write
from ._html import head as page_head
from ._html import png_bytes
from ._html import img_tag as _img
from ._html import pyplot as _plt

__all__ = ["directions_rows", "write_directions_figures", "write_directions_report"]

_COLORS = {"open_loop": "#999999", "paper": "#d95f02", "finepose": "#1b9e77"}
_LABELS = {"open_loop": "open loop", "paper": "paper (Eq. 3)", "finepose": "finepose"}
_LOST = ("lost_tracking", "unreachable")


def _save(fig, path: Path) -> None:
    atomic_write(path, png_bytes(fig, dpi=110))


def _errors_vs_turn(plt, d, path):
    """True position and angle error, corrections and initial-move error against the tilt ψ."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    for k, (c, v) in enumerate(d["controllers"].items()):
        t = [x for x in v["targets"] if x["status"] not in _LOST]
        lost = [x for x in v["targets"] if x["status"] in _LOST]
        jit = (k - 1) * 1.2  # side by side at each tilt
        psi = np.array([x["tilt_deg"] for x in t]) + jit
        kw = dict(color=_COLORS.get(c, "k"), s=14, alpha=0.8)
        axes[0, 0].scatter(psi, [max(x["error_um"], 0.1) for x in t], label=_LABELS.get(c, c), **kw)
        axes[0, 1].scatter(psi, [max(x["angle_error_deg"], 1e-5) for x in t], **kw)
        if c != "open_loop":
            axes[1, 0].scatter(psi, [x["steps"] for x in t], **kw)
            axes[1, 1].scatter(psi, [x["initial_error_um"] for x in t], **kw)
        if lost:
            axes[0, 0].scatter([x["tilt_deg"] + jit for x in lost], [1e3] * len(lost), marker="x",
                               color=_COLORS.get(c, "k"))
    axes[0, 0].axhline(50, color="r", lw=0.8)
    axes[0, 0].set(yscale="log", ylabel="true position error [µm]", title="target point (x at top: not tracked)")
    axes[0, 1].axhline(0.05, color="r", lw=0.8)
    axes[0, 1].set(yscale="log", ylabel="true angle error [deg]", title="orientation")
    axes[1, 0].set(ylabel="corrections", title="corrections to converge")
    axes[1, 1].set(ylabel="true error after the initial move [µm]", title="initial move (paper, finepose)")
    for ax in axes.flat:
        ax.set_xlabel("tilt ψ of the sample normal from the scattering vector [deg]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="lower right", fontsize=8)
    fig.suptitle("The same point from many directions: errors against the turn")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _markers(plt, d, path):
    """Markers the tracker used against tilt and rotation (finepose controller's targets)."""
    v = d["controllers"].get("finepose") or next(iter(d["controllers"].values()))
    t = v["targets"]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    sc = ax.scatter([x["tilt_deg"] for x in t], [x["rotation_deg"] for x in t], c=[x["markers"] for x in t],
                    cmap="viridis", s=40, vmin=0)
    fig.colorbar(sc, ax=ax, label="markers used")
    ax.set(xlabel="tilt ψ [deg]", ylabel="rotation φ about the scattering vector [deg]",
           title="markers in view at each orientation (sample + holder)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def write_directions_figures(results: dict, directory) -> dict:
    """Write the experiment's figures into ``directory``; returns ``{name: path}``."""
    plt = _plt()
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    d = results["directions"]
    figs = {"directions_errors": out / "directions_errors.png", "directions_markers": out / "directions_markers.png"}
    _errors_vs_turn(plt, d, figs["directions_errors"])
    _markers(plt, d, figs["directions_markers"])
    return figs


def directions_rows(results: dict) -> list[dict]:
    """One summary row per controller (tracked targets only for the error columns)."""
    rows = []
    for c, v in results["directions"]["controllers"].items():
        t = v["targets"]
        tr = [x for x in t if x["status"] not in _LOST]
        e = np.array([x["error_um"] for x in tr]) if tr else np.array([np.nan])
        a = np.array([x["angle_error_deg"] for x in tr]) if tr else np.array([np.nan])
        st = [x["steps"] for x in tr] or [0]
        rows.append({
            "controller": c,
            "targets": len(t),
            "tracked": len(tr),
            "within_tolerance": float(np.mean([(x["error_um"] <= 50 and x["angle_error_deg"] <= 0.05) for x in tr]))
            if tr else 0.0,
            "mean_error_um": float(np.mean(e)),
            "max_error_um": float(np.max(e)),
            "max_angle_error_deg": float(np.max(a)),
            "corrections": int(sum(st)),
            "max_steps": int(max(st)),
            "within_one_correction": float(np.mean([s <= 1 for s in st])),
        })
    return rows


def write_directions_report(results: dict, directory, figures: dict | None = None) -> Path:
    """Write ``report.html`` (figures embedded) for a ``--directions`` run; returns its path."""
    out = Path(directory)
    figs = figures if figures is not None else write_directions_figures(results, out)
    e = html.escape
    d = results["directions"]
    head = ("<tr><th>controller</th><th>tracked</th><th>within 50 µm, 0.05°</th><th>mean µm</th><th>max µm</th>"
            "<th>max deg</th><th>corrections</th><th>max</th><th>≤1 correction</th></tr>")
    body = "".join(
        f"<tr><td>{e(_LABELS.get(r['controller'], r['controller']))}</td><td>{r['tracked']}/{r['targets']}</td>"
        f"<td>{100 * r['within_tolerance']:.0f} %</td><td>{r['mean_error_um']:.1f}</td><td>{r['max_error_um']:.1f}</td>"
        f"<td>{r['max_angle_error_deg']:.4f}</td><td>{r['corrections']}</td><td>{r['max_steps']}</td>"
        f"<td>{100 * r['within_one_correction']:.0f} %</td></tr>" for r in directions_rows(results)
    )
    tcols = ("kind", "tilt_deg", "rotation_deg", "status", "steps", "error_um", "angle_error_deg",
             "initial_error_um", "markers")
    detail = ""
    for c, v in d["controllers"].items():
        rows = "".join("<tr>" + "".join(
            f"<td>{x[k]:.4g}</td>" if isinstance(x[k], float) else f"<td>{e(str(x[k]))}</td>" for k in tcols)
            + "</tr>" for x in v["targets"])
        detail += (f"<h3>{e(_LABELS.get(c, c))}</h3><table><tr>" + "".join(f"<th>{k}</th>" for k in tcols)
                   + f"</tr>{rows}</table>")
    g = d.get("gauge_calibration", {})
    sections = "".join(f"<h3>{e(name)}</h3>{_img(p)}" for name, p in figs.items())
    page = page_head("finepose demo --directions", cell_padding="2px 6px") + f"""<h1>finepose demo --directions</h1>
<p>finepose {e(str(results.get('finepose_version')))}, scene {e(str(results.get('scene')))},
rig {e(str(results.get('rig')))}, seed {results.get('seed')}{' (quick)' if results.get('quick') else ''}.
The target point is held at the gauge-volume centre while the sample turns (ψ tilts from the scattering
vector, φ rotations about it, random axes); one learned error model per controller over all targets.
Gauge volume calibrated at {g.get('orientations', 1)} orientation(s). True errors from the twin.</p>
<h2>Summary</h2><table>{head}{body}</table>
<h2>Figures</h2>{sections}
<h2>Targets</h2>{detail}
</body></html>"""
    path = out / "report.html"
    atomic_write(path, page)
    return path
