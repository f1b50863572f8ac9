"""Tables and figures of evaluation results."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# The reference's figures colour depth over 0-5 m and error and sigma over 0-2 m (REFERENCE §6):
# error and sigma over ERROR_SHARE of the depth range's top. Panels use the scene's own range.
ERROR_SHARE = 0.4
DEPTH_PERCENTILES = (2.0, 98.0)


def colour_ranges(*depths) -> tuple[float, float, float]:
    """(depth_min, depth_max, error_max) in metres for colouring one keyframe: percentiles
    DEPTH_PERCENTILES of the first map with valid (> 0, finite) pixels among `depths` (e.g. GT,
    then the triangulated depth), and ERROR_SHARE of depth_max for error and sigma. A 0.4 m
    tabletop and a 30 m hall both fill the colour map; no valid pixel: the reference's 0-5 m."""
    for d in depths:
        if d is None:
            continue
        d = np.asarray(d)
        valid = d[np.isfinite(d) & (d > 0)]
        if valid.size:
            lo, hi = (float(x) for x in np.percentile(valid, DEPTH_PERCENTILES))
            hi = max(hi, lo * 1.01, np.finfo(np.float32).tiny)  # a flat wall still gets a range
            return lo, hi, ERROR_SHARE * hi
    return 0.0, 5.0, ERROR_SHARE * 5.0


def _keyframe_panels(image, normals, tri_depth, depth, sigma, gt_depth=None) -> list[tuple]:
    """(image, title, colormap, (vmin, vmax)) of one keyframe's panel: RGB, normals, triangulated,
    refined, (GT,) sigma(, |error|) — GT and error only where the keyframe has GT depth. Depth is
    coloured over the scene's own range (`colour_ranges` of GT, else the triangulated depth),
    sigma and error over 0 to ERROR_SHARE of its top."""
    has_gt = gt_depth is not None and (gt_depth > 0).any()
    dmin, dmax, emax = colour_ranges(gt_depth if has_gt else None, tri_depth, depth)
    drange, erange = (dmin, dmax), (0.0, emax)
    normals = np.zeros_like(image) if normals is None else np.clip(0.5 - 0.5 * normals, 0, 1)
    panels = [(image, "RGB", None, None), (normals, "normals", None, None),
              (np.where(tri_depth > 0, tri_depth, np.nan), "triangulated (m)", "viridis", drange),
              (depth, "refined (m)", "viridis", drange)]
    if has_gt:
        panels.append((np.where(gt_depth > 0, gt_depth, np.nan), "GT (m)", "viridis", drange))
    panels.append((sigma, "uncertainty sigma (m)", "magma", erange))
    if has_gt:
        error = np.where(gt_depth > 0, np.abs(depth - gt_depth), np.nan)
        panels.append((error, "|error| (m)", "magma", erange))
    return panels


def _draw_row(fig, axes, panels, rgb_title: str = "RGB"):
    for ax, (img, title, cmap, limits) in zip(axes, panels):
        vmin, vmax = limits if cmap else (None, None)
        im = ax.imshow(img, cmap=cmap, vmin=vmin, vmax=vmax)
        ax.set_title(rgb_title if title == "RGB" else title, fontsize=9)
        ax.axis("off")
        if cmap:
            fig.colorbar(im, ax=ax, fraction=0.035)
    for ax in axes[len(panels):]:  # a row without GT has fewer panels
        ax.axis("off")


def _save(fig, path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=70)
    plt.close(fig)
    return path


def refinement_panel(res, path: Path, rows: int = 3) -> Path:
    """The paper's qualitative panel, one evaluated keyframe per row: RGB, normals, triangulated
    depth, refined depth, GT depth, predicted uncertainty (sigma, m) and |refined - GT| (m)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(res.keyframes)
    picks = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(rows, n))})
    fig, axes = plt.subplots(len(picks), 7, figsize=(21, 2.7 * len(picks)), squeeze=False)
    for row, i in zip(axes, picks):
        panels = _keyframe_panels(res.image[i], None if res.normals is None else res.normals[i],
                                  res.tri_depth[i], res.depth[i, -1], res.sigma[i], res.gt_depth[i])
        _draw_row(fig, row, panels, f"RGB, kf {res.keyframes[i]}")
    fig.suptitle(f"{res.name}: {res.gt_depth.shape[1]}x{res.gt_depth.shape[2]}")
    return _save(fig, path)


def sparsification_plot(summaries: dict, path: Path) -> Path:
    """One column per sequence: its sparsification curves (normalised RMSE vs fraction removed:
    predicted sigma, the triangulation residual, the oracle) above its reliability diagram
    (observed vs expected coverage of the Laplace intervals, calibrated and raw sigma)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, s in summaries.items() if "uncertainty" in s]
    fig, axes = plt.subplots(2, len(names), figsize=(5 * len(names), 7.2), squeeze=False)
    for col, name in enumerate(names):
        u = summaries[name]["uncertainty"]
        c, ax = u["curve"], axes[0, col]
        ax.plot(c["fractions"], c["sigma"], label=f"predicted sigma (AUSE {u['ause']:.3f})")
        ax.plot(c["fractions"], c["residual"], label=f"tri. residual (AUSE {u['ause_residual']:.3f})")
        ax.plot(c["fractions"], c["oracle"], "k--", label="oracle")
        ax.set_xlabel("fraction of pixels removed")
        ax.set_ylabel("RMSE / RMSE at 0")
        ax.set_title(name)
        ax.legend(fontsize=8)
        cal, ax = u["calibration"], axes[1, col]
        r = cal["reliability"]
        ax.plot([0, 100], [0, 100], "k--", lw=1, label="calibrated")
        ax.plot(r["expected"], r["observed"], "o-", ms=3,
                label=f"sigma x {cal['sigma_scale']:.2f} (NLL {cal['nll']:.2f})")
        if cal["sigma_scale"] != 1.0:  # the raw sigma at the reported levels
            ax.plot([float(k) for k in cal["raw"]["coverage"]], list(cal["raw"]["coverage"].values()), "s",
                    label=f"raw sigma (NLL {cal['raw']['nll']:.2f})")
        ax.set_xlabel("expected coverage of the Laplace interval (%)")
        ax.set_ylabel("observed coverage (%)")
        ax.set_xlim(0, 100)
        ax.set_ylim(0, 100)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def keyframe_panel(path: Path, image, normals, tri_depth, depth, sigma, gt_depth=None,
                   title: str = "") -> Path:
    """One keyframe as the paper's panel (`_keyframe_panels`), e.g. for `jaxmvd predict`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = _keyframe_panels(image, normals, tri_depth, depth, sigma, gt_depth)
    fig, axes = plt.subplots(1, len(panels), figsize=(3 * len(panels), 2.8), squeeze=False)
    _draw_row(fig, axes[0], panels)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def mesh_figure(path: Path, vertices, faces, colours, cam_to_world, K, size, scale: int = 2) -> Path:
    """A picture of a mesh seen from a camera (cam_to_world [4, 4], K [3, 3] for `size` (H, W)),
    `scale` times that size: points sampled on its faces (by area, several per pixel) splatted
    through a z-buffer, left in the faces' fused colours, right shaded by the angle of their
    normals to the view."""
    import matplotlib.pyplot as plt

    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces)
    height, width = size[0] * scale, size[1] * scale
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    rng = np.random.default_rng(0)
    count = 8 * height * width
    pick = rng.choice(len(faces), size=count, p=area / area.sum()) if area.sum() > 0 else np.zeros(0, int)
    r1, r2 = np.sqrt(rng.random(len(pick))), rng.random(len(pick))
    points = ((1 - r1)[:, None] * tri[pick, 0] + (r1 * (1 - r2))[:, None] * tri[pick, 1]
              + (r1 * r2)[:, None] * tri[pick, 2])
    face_rgb = np.asarray(colours, np.float64)[faces].mean(axis=1) / 255.0
    world_to_cam = np.linalg.inv(cam_to_world)
    cam = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    normal = (cross[pick] / np.maximum(area[pick, None], 1e-12)) @ world_to_cam[:3, :3].T
    z = cam[:, 2]
    safe = np.where(z > 1e-6, z, 1.0)  # guard: points behind the camera are dropped below
    u = np.floor((cam[:, 0] / safe * K[0, 0] + K[0, 2]) * scale).astype(np.int64)
    v = np.floor((cam[:, 1] / safe * K[1, 1] + K[1, 2]) * scale).astype(np.int64)
    ok = (z > 1e-6) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    pixel, depth = (v * width + u)[ok], z[ok]
    order = np.lexsort((depth, pixel))  # by pixel, nearest first
    first = order[np.r_[True, np.diff(pixel[order]) != 0]] if len(order) else order
    rgb = np.ones((height * width, 3))
    rgb[pixel[first]] = face_rgb[pick[ok][first]]
    ray = cam[ok][first] / np.linalg.norm(cam[ok][first], axis=1, keepdims=True)
    grey = np.ones(height * width)
    grey[pixel[first]] = 0.15 + 0.85 * np.abs(np.sum(ray * normal[ok][first], axis=1))
    fig, axes = plt.subplots(1, 2, figsize=(12, 12 * size[0] / size[1] / 2 + 0.5))
    axes[0].imshow(rgb.reshape(height, width, 3))
    axes[1].imshow(grey.reshape(height, width), cmap="gray", vmin=0, vmax=1)
    for ax, title in zip(axes, ("fused colour", "shaded")):
        ax.set_title(f"mesh ({len(faces)} faces), {title}")
        ax.axis("off")
    return _save(fig, path)
