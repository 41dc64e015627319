"""The run report of ``finepose run``: achieved errors per point, drift during the holds, the time
split, gauge-volume checks — one self-contained HTML page drawn from the run summary
(:func:`finepose.run.results.run_summary`), so it can be rebuilt from a journal at any time."""

from __future__ import annotations

import html
import json

import numpy as np

from ..utils import atomic_write
from ._html import head as page_head
from ._html import img_tag, png_bytes
from ._html import pyplot as _plt

__all__ = ["write_run_report"]



def _revised(r) -> str:
    """The sentence on the results' revision with every gauge check (docs/run.md), or nothing."""
    rev = r.get("results_revised")
    if not rev:
        return ""
    prior = ", ".join(f"{k} {v}" for k, v in sorted((rev.get("prior") or {}).items()))
    return (f"The uncertainties of {rev['points']} points were revised at the end of the session with all "
            f"{rev['checks']} gauge checks, those after each point too (the stand's stated stability: {prior}); "
            "the values at the time of each measurement are kept in results.json (<code>at_measurement</code>).")

def _figures(summary) -> list[tuple[str, str]]:
    plt = _plt()
    pts = [p for p in summary["points"] if p["status"] == "done"]
    out = []
    if not pts:
        return out
    x = np.arange(len(pts))
    step = max(1, int(np.ceil(len(pts) / 30)))  # at most ~30 tick labels
    labels = [str(p["index"]) if k % step == 0 else "" for k, p in enumerate(pts)]

    def col(key):
        return np.array([np.nan if p[key] is None else p[key] for p in pts], dtype=float)

    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].errorbar(x, col("position_error_um"), yerr=col("position_uncertainty_k2_um"), fmt="o", color="#1b9e77",
                   capsize=3, label="measured (tracker), U k=2")
    if np.isfinite(col("true_position_error_um")).any():
        ax[0].plot(x, col("true_position_error_um"), "x", color="#d95f02", label="true (twin), worst in hold")
    ax[0].axhline(50, color="k", lw=0.8, ls="--")
    ax[0].set_ylabel("position error [µm]")
    ax[0].legend(fontsize=8)
    ax[1].errorbar(x, col("angle_error_deg"), yerr=col("angle_uncertainty_k2_deg"), fmt="o", color="#1b9e77", capsize=3)
    if np.isfinite(col("true_angle_error_deg")).any():
        ax[1].plot(x, col("true_angle_error_deg"), "x", color="#d95f02")
    ax[1].axhline(0.05, color="k", lw=0.8, ls="--")
    ax[1].set_ylabel("angle error [deg]")
    ax[1].set_xticks(x, labels)
    ax[1].set_xlabel("point")
    fig.suptitle("Achieved error of each measured point against the gauge volume")
    fig.tight_layout()
    out.append(("Achieved errors", img_tag(png_bytes(fig))))
    plt.close(fig)

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
    ax[0].bar(x, col("hold_drift_um"), color="#7570b3")
    ax[0].set_ylabel("drift during the hold [µm]")
    ax[0].set_xticks(x, labels)
    ax[0].set_xlabel("point")
    ax[1].bar(x, col("initial_error_um"), color="#e7298a", label="after the initial move")
    ax[1].bar(x, col("position_error_um"), color="#1b9e77", label="achieved")
    ax[1].set_ylabel("measured error [µm]")
    ax[1].set_xticks(x, labels)
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    out.append(("Hold drift and the servo's correction", img_tag(png_bytes(fig))))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(10, 3.2))
    bottom = np.zeros(len(pts))
    for key, c in (("time_motion_s", "#999999"), ("time_servo_s", "#1b9e77"), ("time_measurement_s", "#d95f02")):
        v = np.nan_to_num(col(key))
        ax.bar(x, v, bottom=bottom, color=c, label=key[5:-2])
        bottom += v
    ax.set_ylabel("world time [s]")
    ax.set_xticks(x, labels)
    ax.set_xlabel("point")
    ax.legend(fontsize=8)
    ax.set_title("Time split per point (motion, servo incl. its tracking, measurement incl. hold tracking)")
    fig.tight_layout()
    out.append(("Time split", img_tag(png_bytes(fig))))
    plt.close(fig)
    return out


def write_run_report(summary: dict, directory):
    """Write ``report.html`` into ``directory`` (atomically); returns its path."""
    from pathlib import Path

    e = html.escape
    r = summary["run"]
    c = r["counts"]

    def f(v, spec):
        return "–" if v is None else format(v, spec)

    rows = "".join(
        f"<tr><td>{p['index']}</td><td>{e(p['status'])}</td><td>{p['attempts']}</td><td>{p['completed_measurements']}</td>"
        f"<td>{f(p['position_error_um'], '.1f')}</td><td>{f(p['position_U95_um'], '.1f')}</td>"
        f"<td>{f(p['angle_error_deg'], '.4f')}</td><td>{f(p['true_position_error_um'], '.1f')}</td>"
        f"<td>{f(p['true_angle_error_deg'], '.4f')}</td><td>{f(p['servo_steps'], 'd')}</td>"
        f"<td>{f(p['initial_error_um'], '.1f')}</td><td>{f(p['hold_drift_um'], '.1f')}</td>"
        f"<td style='text-align:left'>{e(p['reason'] or '')}</td></tr>" for p in summary["points"])
    done = [p for p in summary["points"] if p["status"] == "done"]
    tot = {k: float(np.nansum([p[k] or 0.0 for p in done])) for k in ("time_motion_s", "time_servo_s", "time_measurement_s")}
    checks = "".join(
        f"<li>after point {g['point']}: " + ("first reference at this orientation (baseline)" if g["shift_um"] is None
                                             else f"re-referenced by {g['shift_um']:.1f} µm / {g['shift_deg']:.4f}°")
        + f" (world time {g['world_time_s'] / 60:.1f} min)</li>" for g in r["gauge_checks"])
    figs = "".join(f"<h3>{e(name)}</h3>{img}" for name, img in _figures(summary))
    page = page_head(f"finepose run {r['run_id']}") + f"""<h1>finepose run {e(str(r['run_id']))}</h1>
<p>Journal {e(r['journal'])}, state <b>{e(str(r['state']))}</b>, {r['sessions']} session(s), finepose
{e(str(r['finepose_version']))}, world {e(str(r['world']))} (seed {r['seed']}).
{r['points']} points: {c['done']} done, {c['skipped']} skipped, {c['failed']} failed, {c['pending']} pending.
{r['commands']} robot commands ({r['interrupted_commands']} interrupted), {r['partial_measurements']} partial
instrument measurement(s).</p>
<p>Errors are those of the measurement point against the gauge volume as the tracker measured them
(mean of the hold samples); U95 is the radius around the measured error vector that holds the true one
with 95 % by the full budget (tracker random and systematic parts, the gauge-volume measurement, the
rig's drift since the last re-reference, the arm after acceptance; docs/run.md); the error bars are
k = 2 along the largest axis. In the twin the true errors (worst during the hold) are shown beside them.
{_revised(r)}</p>
<h2>Time split (world time)</h2><p>motion {tot['time_motion_s'] / 60:.1f} min, servo {tot['time_servo_s'] / 60:.1f} min,
measurement {tot['time_measurement_s'] / 60:.1f} min; wall time {r['wall_time_s']:.1f} s.</p>
<h2>Gauge-volume checks</h2><ul>{checks or '<li>none</li>'}</ul>
<h2>Points</h2><table><tr><th>point</th><th>status</th><th>attempts</th><th>measured</th><th>error µm</th>
<th>U95 µm</th><th>angle °</th><th>true µm</th><th>true °</th><th>steps</th><th>initial µm</th><th>drift µm</th>
<th>reason</th></tr>{rows}</table>
<h2>Figures</h2>{figs}
<h2>Inputs (sha256)</h2><pre>{e(json.dumps(r['inputs_sha256'], indent=1))}</pre>
</body></html>"""
    return atomic_write(Path(directory) / "report.html", page)
