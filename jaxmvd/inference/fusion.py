"""A predict folder's depth maps fused into a mesh (`jaxmvd predict --mesh`, `jaxmvd fuse`).

    OUT/mesh.ply      the fused TSDF's surface (binary PLY, vertex colours, triangles)
    OUT/mesh.png      a picture of it from behind the first keyframe
    OUT/summary.json  gains "mesh": voxel, truncation, weights, volume, vertices, faces, seconds
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from jaxmvd.data import prepare_frame
from jaxmvd.fusion import extract_mesh, fuse, pixel_weights, write_mesh


def fuse_predictions(seq, out_dir: Path, frames: list[str], size, *, weights: str = "sigma",
                     max_sigma: float | None = None, voxel: float | None = None, trunc: float | None = None,
                     log=print) -> dict:
    """OUT/mesh.ply from the finished keyframes `frames` (names) of a predict folder: their depth
    and sigma NPY files, images and K at the working size `size`, and poses; keyframes whose sigma
    is unknown (nothing triangulated) are left out. Returns the mesh's summary."""
    out_dir = Path(out_dir)
    index = {name: i for i, name in enumerate(seq.names)}
    depths, sigmas, images, Ks, poses, unknown = [], [], [], [], [], []
    for name in frames:
        record = json.loads((out_dir / "frames" / f"{name}.json").read_text())
        frame = seq[index[name]]
        image, K, _ = prepare_frame(frame, size)
        depths.append(np.load(out_dir / "depth" / f"{name}.npy"))
        sigmas.append(np.load(out_dir / "uncertainty" / f"{name}.npy"))
        images.append(image)
        Ks.append(K)
        poses.append(frame.cam_to_world)
        unknown.append(bool(record.get("sigma_unknown")))
    if not frames or all(unknown):
        raise ValueError(f"{out_dir}: no keyframe with a known depth to fuse")
    depths = np.stack(depths)
    w = pixel_weights(depths, np.stack(sigmas), weights, max_sigma, np.asarray(unknown))
    t = time.perf_counter()
    volume, spec = fuse(depths, np.stack(Ks), np.stack(poses), w, np.stack(images), voxel=voxel, trunc=trunc)
    integrate_s = time.perf_counter() - t
    t = time.perf_counter()
    vertices, faces, colours = extract_mesh(volume, spec)
    mesh_s = time.perf_counter() - t
    path = write_mesh(out_dir / "mesh.ply", vertices, faces, colours)
    if len(faces):
        from jaxmvd.evaluation.report import mesh_figure

        # Seen from behind the first keyframe, pulled back by a third of the median depth.
        view = np.array(poses[0], np.float64)
        view[:3, 3] -= view[:3, 2] * (np.median(depths[depths > 0]) / 3)
        mesh_figure(out_dir / "mesh.png", vertices, faces, colours, view, Ks[0], size)
    nx, ny, nz = spec.shape
    log(f"mesh: {len(vertices)} vertices, {len(faces)} faces in {path} (voxel {spec.voxel:.3g}, truncation "
        f"{spec.trunc:.3g}, {nx}x{ny}x{nz} voxels, {weights} weights; {integrate_s:.1f} s to integrate "
        f"{len(frames)} keyframes, {mesh_s:.1f} s to mesh)")
    return {"path": str(path), "vertices": int(len(vertices)), "faces": int(len(faces)), "voxel": spec.voxel,
            "trunc": spec.trunc, "shape": list(spec.shape), "origin": list(spec.origin), "weights": weights,
            "max_sigma": max_sigma, "keyframes": len(frames) - int(sum(unknown)),
            "integrate_s": integrate_s, "mesh_s": mesh_s}
