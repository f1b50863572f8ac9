"""Tables and figures of evaluation results."""

from __future__ import annotations

from pathlib import Path

import numpy as np

TABLE_COLUMNS = ("abs_rel", "sq_rel", "rmse", "log_rmse", "irmse", "sc_inv", "mad",
                 "delta_1.05", "delta_1.10", "delta_1.25", "delta_1.25^2", "delta_1.25^3")

PROTOCOL = (
    "Protocol (REFERENCE §6): {h}x{w}; metrics per image over pixels with GT > 0 and a valid "
    "triangulated depth (0.1 < z < 10 m in at least one view), then averaged over keyframes; no "
    "median scaling; no depth cap. Coverage = % of GT-valid pixels with a triangulated depth. "
    "rho_S = Spearman correlation with |error| of the residual norm (res) and of -sqrt(Hessian) "
    "(hess); positive = the score ranks errors. Views: fixed offsets (mirrored at the ends) or "
    "the adaptive policy (t_r = 0.1 rad, t_d = 0.08 m, 4 views)."
)


def triangulation_table(rows, size) -> str:
    """Markdown table of (sequence, policy, flow source, offsets, summary dict) rows."""
    head = ["sequence", "views", "flow", *TABLE_COLUMNS, "coverage %", "rho_S res", "rho_S hess", "n"]
    lines = [PROTOCOL.format(h=size[0], w=size[1]), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, policy, source, offsets, s in rows:
        views = f"fixed {tuple(offsets)}" if policy == "fixed" else "adaptive"
        cells = [name, views, source] + [f"{s[k]:.3f}" if not k.startswith("delta") else f"{s[k]:.1f}"
                                         for k in TABLE_COLUMNS]
        cells += [f"{s['coverage']:.1f}", f"{s['spearman_residual']:.3f}",
                  f"{s['spearman_neg_sqrt_hessian']:.3f}", str(s["keyframes"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _robust_max(x: np.ndarray) -> float:
    """95th percentile for a colour scale; 1 where that is 0 (an all-zero map)."""
    return float(np.percentile(x, 95)) or 1.0


def triangulation_figure(results: dict, path: Path, index: int | None = None) -> Path:
    """Panel: GT depth, triangulated depth and |error| per flow source, residual, sqrt(H)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sources = list(results)
    first = results[sources[0]]
    index = len(first.keyframes) // 2 if index is None else index
    gt = first.gt[index]
    vmax = float(np.percentile(gt[gt > 0], 99)) if (gt > 0).any() else 5.0
    fig, axes = plt.subplots(len(sources), 5, figsize=(17, 3.0 * len(sources)), squeeze=False)
    for row, source in zip(axes, sources):
        r = results[source]
        depth = r.depth[index]
        err = np.where((depth > 0) & (gt > 0), np.abs(depth - gt), np.nan)
        panels = [
            (gt, "GT depth (m)", "viridis", 0, vmax),
            (np.where(depth > 0, depth, np.nan), f"triangulated, {source} flow (m)", "viridis", 0, vmax),
            (err, "|error| (m)", "magma", 0, 0.5),
            (r.residual[index], "residual norm (m)", "magma", 0, _robust_max(r.residual[index])),
            (r.sqrt_hessian[index], "sqrt Hessian", "cividis", 0, _robust_max(r.sqrt_hessian[index])),
        ]
        for ax, (img, title, cmap, lo, hi) in zip(row, panels):
            im = ax.imshow(img, cmap=cmap, vmin=lo, vmax=hi)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
            fig.colorbar(im, ax=ax, fraction=0.035)
    fig.suptitle(f"{first.gt.shape[1]}x{first.gt.shape[2]}, keyframe {first.keyframes[index]}, "
                 f"views {first.views[index]}")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


PANEL_LIMITS = {"depth": 5.0, "error": 2.0}  # metres, as the reference's figures (REFERENCE §6)


def refinement_panel(res, path: Path, rows: int = 3) -> Path:
    """The paper's qualitative panel, one keyframe per row: RGB, normals, triangulated depth,
    refined depth, GT depth, predicted uncertainty (sigma, m) and |refined - GT| (m)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(res.keyframes)
    picks = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(rows, n))})
    fig, axes = plt.subplots(len(picks), 7, figsize=(21, 2.7 * len(picks)), squeeze=False)
    dmax, emax = PANEL_LIMITS["depth"], PANEL_LIMITS["error"]
    for row, i in zip(axes, picks):
        gt = res.gt_depth[i]
        refined = res.depth[i, -1]
        err = np.where(gt > 0, np.abs(refined - gt), np.nan)
        normals = (np.zeros_like(res.image[i]) if res.normals is None
                   else np.clip(0.5 - 0.5 * res.normals[i], 0, 1))
        tri = np.where(res.tri_depth[i] > 0, res.tri_depth[i], np.nan)
        panels = [(res.image[i], "RGB", None, None), (normals, "normals", None, None),
                  (tri, "triangulated (m)", "viridis", dmax), (refined, "refined (m)", "viridis", dmax),
                  (np.where(gt > 0, gt, np.nan), "GT (m)", "viridis", dmax),
                  (res.sigma[i], "uncertainty sigma (m)", "magma", emax), (err, "|error| (m)", "magma", emax)]
        for ax, (img, title, cmap, vmax) in zip(row, panels):
            im = ax.imshow(img, cmap=cmap, vmin=0 if cmap else None, vmax=vmax)
            ax.set_title(f"{title}, kf {res.keyframes[i]}" if title == "RGB" else title, fontsize=9)
            ax.axis("off")
            if cmap:
                fig.colorbar(im, ax=ax, fraction=0.035)
    fig.suptitle(f"{res.name}: {res.gt_depth.shape[1]}x{res.gt_depth.shape[2]}")
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)
    return Path(path)


def sparsification_plot(summaries: dict, path: Path) -> Path:
    """Sparsification curves (normalised RMSE vs fraction removed): predicted sigma, the
    triangulation residual, and the oracle, one panel per sequence."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, s in summaries.items() if "uncertainty" in s]
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        u = summaries[name]["uncertainty"]
        c = u["curve"]
        ax.plot(c["fractions"], c["sigma"], label=f"predicted sigma (AUSE {u['ause']:.3f})")
        ax.plot(c["fractions"], c["residual"], label=f"tri. residual (AUSE {u['ause_residual']:.3f})")
        ax.plot(c["fractions"], c["oracle"], "k--", label="oracle")
        ax.set_xlabel("fraction of pixels removed")
        ax.set_ylabel("RMSE / RMSE at 0")
        ax.set_title(name)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)
