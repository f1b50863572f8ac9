"""Mesh metrics of an evaluation (`experiments/evaluate.py --mesh`): every depth row of a
sequence's keyframes fused into a mesh and scored against the fusion of the GT depth maps at the
same keyframes, bounds and voxel size (`jaxmvd.fusion.mesh.mesh_metrics`: accuracy, completeness,
Chamfer, precision, recall, F-score at 5 cm, TransformerFusion's protocol: distances capped at
1 m, predicted points where the GT depth never looked left out of accuracy and precision).
`mesh_whole` holds the same rows scored on every predicted point with no cap.

Rows: `triangulated`, `baseline` (the classical filter), `refined_uniform`, `refined_sigma`
(weights 1 / sigma^2, capped) and `refined_cut` (uniform, pixels with sigma above the cut left
out: `max_sigma` metres, or by default sigma above MESH_RELATIVE_CUT of the refined depth).
"""

from __future__ import annotations

import numpy as np

from jaxmvd.data import prepare_frame
from jaxmvd.fusion import extract_mesh, fuse, pixel_weights, volume_spec
from jaxmvd.fusion.mesh import scores_of, surface_distances

MESH_ROWS = ("triangulated", "baseline", "refined_uniform", "refined_sigma", "refined_cut")
MESH_RELATIVE_CUT = 0.1  # the default cut: sigma above 10 % of the depth


def keyframe_cameras(seq, keyframes, size) -> tuple[np.ndarray, np.ndarray]:
    """(K [N, 3, 3] at the working size, cam_to_world [N, 4, 4]) of the keyframes."""
    Ks = np.stack([prepare_frame(seq[k], size)[1] for k in keyframes])
    return Ks, np.stack([seq.cam_to_world[k] for k in keyframes])


def mesh_table(res, seq, size, voxel: float | None = None, max_sigma: float | None = None,
               count: int = 200_000, thresholds=()) -> dict:
    """The mesh entries of one sequence's `KeyframeResults` for its summary (refined rows only
    where it has a refinement): `mesh` {row: metrics}, `mesh_whole` {row: metrics of the whole
    mesh}, `mesh_reference` (the GT mesh's voxel, truncation, volume, faces, the share of its
    volume observed, the cut) and, given `thresholds`, `mesh_sigma_thresholds` {t: {"protocol",
    "whole"}}: the sigma-weighted volume meshed where its weight is at least t median-sigma
    pixels (`extract_mesh`'s min_weight; the refined_sigma row is t = MIN_MESH_WEIGHT)."""
    Ks, poses = keyframe_cameras(seq, res.keyframes, size)
    colours = np.asarray(res.image, np.float32) * 255.0
    gt = np.asarray(res.gt_depth, np.float32)
    spec = volume_spec(gt, Ks, poses, voxel=voxel)
    ref_volume = fuse(gt, Ks, poses, pixel_weights(gt, mode="uniform"), colours, spec)[0]
    ref = extract_mesh(ref_volume, spec)
    if len(ref[1]) == 0:
        raise ValueError(f"{res.name}: the GT depth maps fuse to no surface")
    def ones_of(depth):
        return pixel_weights(depth, mode="uniform")

    rows = {"triangulated": (res.tri_depth, ones_of(res.tri_depth)),
            "baseline": (res.baseline, ones_of(res.baseline))}
    if res.depth is not None:
        refined, sigma = np.asarray(res.depth[:, -1], np.float32), np.asarray(res.sigma, np.float32)
        keep = sigma <= (max_sigma if max_sigma is not None else MESH_RELATIVE_CUT * refined)
        rows["refined_uniform"] = (refined, ones_of(refined))
        rows["refined_sigma"] = (refined, pixel_weights(refined, sigma, "sigma"))
        rows["refined_cut"] = (refined, np.where(keep, ones_of(refined), 0.0))
    observed = (ref_volume["weight"], spec)

    def scores(mesh):  # (protocol, whole mesh) from one sampling
        distances = surface_distances(mesh[:2], ref[:2], count)
        return scores_of(distances, observed=observed), scores_of(distances, max_distance=None)

    out, whole, sigma_volume = {}, {}, None
    for row, (depth, w) in rows.items():
        volume = fuse(np.asarray(depth, np.float32), Ks, poses, w, colours, spec)[0]
        out[row], whole[row] = scores(extract_mesh(volume, spec))
        if row == "refined_sigma":
            sigma_volume = volume  # (the thresholds below re-mesh it; the other volumes go)
    cut = f"sigma <= {max_sigma:g}" if max_sigma is not None else f"sigma <= {MESH_RELATIVE_CUT:g} x depth"
    reference = {"voxel": spec.voxel, "trunc": spec.trunc, "shape": list(spec.shape),
                 "faces": int(len(ref[1])), "observed": float(np.mean(ref_volume["weight"] > 0)),
                 "cut": cut}
    entries = {"mesh": out, "mesh_whole": whole, "mesh_reference": reference}
    if thresholds and sigma_volume is not None:
        entries["mesh_sigma_thresholds"] = {
            f"{t:g}": dict(zip(("protocol", "whole"), scores(extract_mesh(sigma_volume, spec, min_weight=t))))
            for t in thresholds}
    return entries


def format_mesh_table(summaries: dict) -> str:
    """A Markdown table of every sequence's mesh rows."""
    lines = ["| sequence | row | accuracy (m) | completeness (m) | Chamfer (m) | precision % | recall % "
             "| F-score % |", "|---|---|---|---|---|---|---|---|"]
    for name, s in summaries.items():
        if "mesh" not in s:
            continue
        for row in MESH_ROWS:
            if row in s["mesh"]:
                m = s["mesh"][row]
                lines.append(f"| {name} | {row} | {m['accuracy']:.3f} | {m['completeness']:.3f} | "
                             f"{m['chamfer']:.3f} | {m['precision']:.1f} | {m['recall']:.1f} | "
                             f"{m['f_score']:.1f} |")
    return "\n".join(lines)
