"""Figures of the RRBC study like seed 001 Figs. 2-4 and 8-11 (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._html import pyplot as _plt

__all__ = ["write_figures"]


def write_figures(experiments, directory) -> list[Path]:
    """Write PNG figures for a list of :class:`finepose.experiments.rrbc.RRBCExperiment`.

    Per sensor: ``<sensor>_distances.png`` (Fig. 2: histograms of the three marker distances, mm),
    ``<sensor>_psi.png`` (Fig. 3, deg), ``<sensor>_delta.png`` (Fig. 4, deg),
    ``<sensor>_angle_errors.png`` (Figs. 8-9: rho_unc and rho_cor per target, deg) and
    ``<sensor>_position_errors.png`` (Figs. 10-11: delta_unc and delta_cor per target, mm).
    Returns the paths written.
    """
    plt = _plt()
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for e in experiments:
        name = e.sensor
        fig, axes = plt.subplots(3, 1, figsize=(5, 7))
        for k, ax in enumerate(axes):
            L = e.lengths[:, k] * 1e3
            ax.hist(L, bins=40)
            ax.set_xlabel(f"L{k + 1} [mm]  (sigma_L/L = {e.sigma_L_over_L[k] * 100:.3f} %)")
        axes[0].set_title(f"{name}: marker distances (cf. seed 001 Fig. 2)")
        fig.tight_layout()
        paths.append(out / f"{name}_distances.png")
        fig.savefig(paths[-1], dpi=100)
        plt.close(fig)
        for key, data, title in (("psi", np.rad2deg(e.psi), "psi [deg] (Fig. 3)"),
                                 ("delta", np.rad2deg(e.delta), "Delta [deg] (Fig. 4)")):
            fig, ax = plt.subplots(figsize=(5, 3.5))
            ax.hist(data, bins=50)
            ax.set_xlabel(title)
            ax.set_title(name)
            fig.tight_layout()
            paths.append(out / f"{name}_{key}.png")
            fig.savefig(paths[-1], dpi=100)
            plt.close(fig)
        r = e.result
        for key, unc, cor, unit in (("angle_errors", np.rad2deg(r.rho_unc), np.rad2deg(r.rho_cor), "deg"),
                                    ("position_errors", r.delta_unc * 1e3, r.delta_cor * 1e3, "mm")):
            fig, axes = plt.subplots(2, 1, figsize=(6, 5))
            k = np.arange(1, len(unc) + 1)
            axes[0].bar(k, unc)
            axes[0].set_ylabel(f"uncorrected [{unit}]")
            axes[1].bar(k, cor, color="tab:orange")
            axes[1].set_ylabel(f"corrected [{unit}]")
            axes[1].set_xlabel("target k")
            axes[0].set_title(f"{name}: {'rho' if unit == 'deg' else 'delta'} per target (Figs. 8-11)")
            fig.tight_layout()
            paths.append(out / f"{name}_{key}.png")
            fig.savefig(paths[-1], dpi=100)
            plt.close(fig)
    return paths
