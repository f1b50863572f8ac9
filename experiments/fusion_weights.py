"""What per-pixel fusion weights could buy a mesh, and how much of it sigma buys: refined depth
fused with uniform weights, with sigma's (the default), with weights from the true error (an
oracle: the best any per-pixel confidence could do), and with a GT-free multi-view consistency
filter, all scored as `evaluate.py --mesh` scores (TransformerFusion's protocol).

    python experiments/evaluate.py --checkpoint runs/default embedded --keyframes 150:200:5 \\
        --save-maps runs/maps
    python experiments/fusion_weights.py runs/maps/embedded.npz --json fusion_weights.json

Each MAPS file is what `evaluate.py --save-maps` writes; files with the same name (seeds, in
different folders) are averaged in the printed table (mean ± half the spread).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CUT = 0.1  # relative: the refined_cut row's default, sigma <= 0.1 x depth
ERROR_FLOOR = 0.005  # relative, as sigma's floor in `pixel_weights`
CONSISTENCY = (0.05, 1)  # (relative depth agreement, other keyframes that must agree)


def oracle_weights(depth, gt):
    """1 / error², the error floored as sigma is, in units of the median GT pixel's weight; a
    pixel without GT gets that median weight (it is mostly where the reference never looked)."""
    valid, has_gt = depth > 0, (depth > 0) & (gt > 0)
    err = np.maximum(np.abs(depth - gt), ERROR_FLOOR * depth)
    w = np.where(has_gt, 1.0 / np.where(has_gt, err, 1.0) ** 2, 0.0)
    w = w / np.median(w[has_gt])
    return np.where(has_gt, w, valid.astype(np.float64)).astype(np.float32)


def consistent_views(depths, K, cam_to_world, tolerance: float) -> np.ndarray:
    """[N, H, W] count of the other keyframes whose depth map agrees with each pixel's 3-D point
    (its projected depth within `tolerance` relative, at the nearest pixel): the geometric
    consistency filter of MVS fusion (COLMAP, MVSNet), which needs no GT."""
    from jaxmvd.geometry.host import transform, unproject

    n, h, w = depths.shape
    counts = np.zeros((n, h, w), np.int32)
    for i in range(n):
        world = transform(unproject(depths[i], K[i]), cam_to_world[i])
        for j in set(range(n)) - {i}:
            cam = transform(world, np.linalg.inv(cam_to_world[j]))
            z = cam[..., 2]
            front = (depths[i] > 0) & (z > 1e-6)  # points behind camera j are not compared
            proj = cam @ np.asarray(K[j], np.float64).T / np.where(front, z, 1.0)[..., None]
            uj, vj = np.round(proj[..., 0]).astype(int), np.round(proj[..., 1]).astype(int)
            inside = front & (uj >= 0) & (uj < w) & (vj >= 0) & (vj < h)
            dj = np.zeros_like(z)
            dj[inside] = depths[j][vj[inside], uj[inside]]
            counts[i] += inside & (dj > 0) & (np.abs(dj - z) <= tolerance * z)
    return counts


def spearman(a, b) -> float:
    """Rank correlation of two 1-D arrays (ties broken by order; enough for a ranking summary)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def study(path: Path) -> dict:
    from jaxmvd.fusion import extract_mesh, fuse, mesh_metrics, pixel_weights, volume_spec
    from jaxmvd.fusion.mesh import MIN_MESH_WEIGHT

    m = np.load(path)
    K, poses, gt = m["K"], m["cam_to_world"], m["gt"]
    depth, sigma, colours = m["refined"], m["sigma"], m["image"] * 255.0
    spec = volume_spec(gt, K, poses)
    reference = fuse(gt, K, poses, pixel_weights(gt, mode="uniform"), colours, spec)[0]
    ref_mesh = extract_mesh(reference, spec)
    uniform = pixel_weights(depth, mode="uniform")
    with_sigma = pixel_weights(depth, sigma, "sigma")
    oracle = oracle_weights(depth, gt)
    has_gt = (depth > 0) & (gt > 0)
    rel_err = np.abs(depth - gt) / np.where(has_gt, gt, 1.0)
    agree = consistent_views(depth, K, poses, CONSISTENCY[0]) >= CONSISTENCY[1]
    any_weight = 1e-6  # mesh every observed voxel, as uniform fusion does
    rows = {
        "uniform": (uniform, any_weight),
        "sigma (default)": (with_sigma, MIN_MESH_WEIGHT),
        "sigma, every observed voxel": (with_sigma, any_weight),
        f"sigma cut ({CUT:g} x depth)": (np.where(sigma <= CUT * depth, uniform, 0.0), any_weight),
        "oracle 1/err²": (oracle, MIN_MESH_WEIGHT),
        "oracle 1/err², every observed voxel": (oracle, any_weight),
        f"oracle cut (error {CUT:g} x depth)": (np.where(has_gt & (rel_err > CUT), 0.0, uniform), any_weight),
        f"consistent in {CONSISTENCY[1]}+ keyframe(s) at {CONSISTENCY[0]:g}": (np.where(agree, uniform, 0.0),
                                                                              any_weight),
    }
    out = {"keyframes": m["keyframes"].tolist(),
           "spearman_sigma_error": spearman(sigma[has_gt] / depth[has_gt], rel_err[has_gt]),
           "consistent_share": float(agree[depth > 0].mean()),
           "median_rel_error": {"consistent": float(np.median(rel_err[has_gt & agree])),
                                "inconsistent": float(np.median(rel_err[has_gt & ~agree]))},
           "mesh": {}}
    for label, (weights, min_weight) in rows.items():
        volume = fuse(depth, K, poses, np.asarray(weights, np.float32), colours, spec)[0]
        mesh = extract_mesh(volume, spec, min_weight=min_weight)
        out["mesh"][label] = mesh_metrics(mesh[:2], ref_mesh[:2], observed=(reference["weight"], spec))
        s = out["mesh"][label]
        print(f"{path}: {label:44s} F {s['f_score']:5.1f}  Chamfer {s['chamfer']:.3f}", flush=True)
    return out


def table(results: dict) -> str:
    """Markdown: per map name, each row's F-score and Chamfer, mean ± half the spread over files."""
    by_name = {}
    for path, res in results.items():
        by_name.setdefault(Path(path).stem, []).append(res)
    lines = []
    for name, group in by_name.items():
        rho = [g["spearman_sigma_error"] for g in group]
        lines += [f"### {name} ({len(group)} file(s); Spearman(sigma, error) "
                  + " / ".join(f"{r:.3f}" for r in rho) + ")", "",
                  "| weights | F-score % | Chamfer (m) | accuracy | completeness |", "|---|---|---|---|---|"]
        for row in group[0]["mesh"]:
            cells = []
            for key in ("f_score", "chamfer", "accuracy", "completeness"):
                v = np.array([g["mesh"][row][key] for g in group])
                digits = 1 if key == "f_score" else 3
                spread = f" ± {np.ptp(v) / 2:.{digits}f}" if len(v) > 1 else ""
                cells.append(f"{v.mean():.{digits}f}{spread}")
            lines.append(f"| {row} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("maps", type=Path, nargs="+", help="files written by evaluate.py --save-maps")
    p.add_argument("--json", type=Path, help="write every file's rows here")
    args = p.parse_args(argv)
    for path in args.maps:
        if not path.is_file():
            p.error(f"{path}: no such maps file (evaluate.py --save-maps DIR writes DIR/NAME.npz)")
        if "refined" not in np.load(path).files:
            p.error(f"{path}: no refined depth in it (evaluate.py was run without --checkpoint)")
    results = {str(path): study(path) for path in args.maps}
    print(table(results))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
