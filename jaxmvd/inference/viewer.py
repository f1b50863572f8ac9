"""A predict folder as a Rerun recording (`--rerun FILE.rrd`; rerun-sdk, the `viewer` extra).

    world                 OpenCV axes (x right, y down, z forward: Rerun's RDF)
    world/camera          each keyframe's pose and pinhole K, on the `keyframe` timeline
    world/camera/image    its RGB at the working size
    world/camera/depth    refined depth (metres; Rerun back-projects it through the pinhole)
    world/camera/sigma    sigma as a colour map (0 .. its 98th percentile)
    world/points          the fused point cloud (points.ply), static
    world/mesh            the fused mesh (mesh.ply), static, where there is one

Open it with `rerun FILE.rrd`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxmvd.data import prepare_frame
from jaxmvd.inference.outputs import read_json, write_json


def _colour_map(values: np.ndarray, vmax: float) -> np.ndarray:
    from matplotlib import colormaps

    scaled = np.clip(np.nan_to_num(values) / max(vmax, 1e-12), 0.0, 1.0)
    return (255 * colormaps["magma"](scaled)[..., :3]).astype(np.uint8)


def write_recording(path: Path, seq, out_dir: Path, frames: list[str], size) -> Path:
    """Write the recording of a predict folder's finished keyframes `frames` (names)."""
    try:
        import rerun as rr
    except ImportError as err:
        raise ValueError("--rerun needs rerun-sdk: pip install 'jaxmvd[viewer]' (or rerun-sdk)") from err
    from plyfile import PlyData

    out_dir, path = Path(out_dir), Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("jaxmvd")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    index = {name: i for i, name in enumerate(seq.names)}
    for i, name in enumerate(frames):
        frame = seq[index[name]]
        image, K, _ = prepare_frame(frame, size)
        depth = np.load(out_dir / "depth" / f"{name}.npy")
        sigma = np.load(out_dir / "uncertainty" / f"{name}.npy")
        rec.set_time("keyframe", sequence=i)
        pose = frame.cam_to_world
        rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        rec.log("world/camera", rr.Pinhole(image_from_camera=K, width=size[1], height=size[0]))
        rec.log("world/camera/image", rr.Image(np.clip(np.round(image), 0, 255).astype(np.uint8)))
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        rec.log("world/camera/depth", rr.DepthImage(depth, meter=1.0))
        finite = sigma[np.isfinite(sigma)]
        vmax = float(np.percentile(finite, 98)) if finite.size else 1.0
        rec.log("world/camera/sigma", rr.Image(_colour_map(sigma, vmax)))
    points_path = out_dir / "points.ply"
    if points_path.is_file():
        v = PlyData.read(str(points_path))["vertex"]
        rec.log("world/points", rr.Points3D(np.stack([v["x"], v["y"], v["z"]], axis=-1),
                                            colors=np.stack([v["red"], v["green"], v["blue"]], axis=-1)),
                static=True)
    mesh_path = out_dir / "mesh.ply"
    if mesh_path.is_file():
        data = PlyData.read(str(mesh_path))
        v = data["vertex"]
        faces = np.stack(data["face"]["vertex_indices"]) if len(data["face"]) else np.zeros((0, 3), np.int32)
        rec.log("world/mesh", rr.Mesh3D(vertex_positions=np.stack([v["x"], v["y"], v["z"]], axis=-1),
                                        triangle_indices=faces.astype(np.uint32),
                                        vertex_colors=np.stack([v["red"], v["green"], v["blue"]], axis=-1)),
                static=True)
    rec.flush()  # everything on disk before the file is read
    summary = out_dir / "summary.json"
    if summary.is_file():
        data = read_json(summary, "the predict run's summary")
        data["rerun"] = str(path)
        write_json(summary, data)
    return path
