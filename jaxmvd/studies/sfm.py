"""Poses by structure from motion against a sequence's own: the pose step run on the images alone
(no pose or depth file is read by it), the camera path compared after a Sim(3), and the refined
depth and sigma with the reconstructed poses against the same with the given ones
(experiments/sfm_study.py, docs/results/sfm.md)."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from jaxmvd.data.sequence import Sequence
from jaxmvd.sfm import PosesSettings, reconstruct_sequence, trajectory_error


def images_only_folder(seq, folder: Path, frames=None) -> dict[str, int]:
    """Symlinks to the sequence's image files (frames `frames`, default all) in `folder`, named
    by their index so that no layout's names collide; returns {link name: frame index}."""
    folder.mkdir(parents=True, exist_ok=True)
    names = {}
    for i in (range(len(seq)) if frames is None else frames):
        path = Path(seq.image_paths[i]).resolve()
        name = f"{i:06d}{path.suffix.lower()}"
        (folder / name).symlink_to(path)
        names[name] = i
    return names


def with_poses(seq, indices: list[int], cam_to_world: np.ndarray) -> Sequence:
    """The frames `indices` of a file-backed sequence with other camera-to-world poses (its images,
    depth and calibration otherwise)."""
    depth_k = seq.depth_intrinsics
    if depth_k is not None and not isinstance(depth_k, str):
        depth_k = depth_k[indices]
    depth = None if seq.depth_paths is None else [seq.depth_paths[i] for i in indices]
    out = Sequence(seq.root, seq.format, [seq.names[i] for i in indices],
                   [seq.image_paths[i] for i in indices], cam_to_world, seq.intrinsics[indices], depth,
                   seq.depth_scale, depth_k, seq.depth_invalid, check_files=False)
    out._image_size, out._depth_size = seq._image_size, seq._depth_size
    return out


def reconstruct_study(seq, settings: PosesSettings, work: Path | None = None, frames=None, log=print) -> dict:
    """Run the pose step on a sequence's images (frames `frames`) and compare it with the given
    poses: {"record": the pose step's record, "trajectory": ATE after Sim(3), "seconds_per_frame",
    "poses": {frame index: camera-to-world aligned into the given poses' frame and units},
    "indices": the registered frames}."""
    own = work is None
    work = Path(tempfile.mkdtemp(prefix="jaxmvd_sfm_")) if own else Path(work)
    try:
        src = work / "source"
        shutil.rmtree(src, ignore_errors=True)
        names = images_only_folder(seq, src, frames)
        t = time.perf_counter()
        record = reconstruct_sequence(src, work / "seq", settings, log=log)
        seconds = time.perf_counter() - t
        from jaxmvd.data import open_sequence

        rebuilt = open_sequence(work / "seq", "colmap")
        indices = [names[f"{name}{Path(p).suffix.lower()}"]
                   for name, p in zip(rebuilt.names, rebuilt.image_paths)]
        given = seq.cam_to_world[indices]
        out = {"record": record, "seconds_per_frame": seconds / len(names), "indices": indices,
               "registration_rate": len(indices) / len(names)}
        if len(indices) >= 3:
            err = trajectory_error(rebuilt.cam_to_world, given)
            sim = err.pop("sim3")
            out["trajectory"] = err
            out["aligned"] = sim.apply_poses(rebuilt.cam_to_world)
        else:  # a pair: the relative pose, its translation scaled to the given one's length
            out["trajectory"] = pair_error(rebuilt.cam_to_world, given)
            out["aligned"] = align_pair(rebuilt.cam_to_world, given)
        return out
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)


def _relative(poses):
    return np.linalg.inv(poses[1]) @ poses[0]


def pair_error(estimated: np.ndarray, reference: np.ndarray) -> dict:
    """Errors of a two-view reconstruction: the relative rotation (degrees) and the angle between
    the translation directions (degrees)."""
    e, r = _relative(estimated), _relative(reference)
    rot = e[:3, :3].T @ r[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1.0, 1.0)))
    te, tr = e[:3, 3], r[:3, 3]
    cos = np.dot(te, tr) / max(np.linalg.norm(te) * np.linalg.norm(tr), 1e-12)
    direction = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return {"rotation_deg": float(angle), "translation_direction_deg": direction, "frames": 2}


def align_pair(estimated: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The two estimated cameras placed so that the first is the reference's first and their
    distance is the reference's (the only similarity two cameras fix)."""
    e = np.asarray(estimated, np.float64)
    scale = np.linalg.norm(reference[1][:3, 3] - reference[0][:3, 3]) / max(
        np.linalg.norm(e[1][:3, 3] - e[0][:3, 3]), 1e-12)
    to_first = reference[0] @ np.linalg.inv(e[0])  # rigid: e[0] -> reference[0]
    out = []
    for pose in e:
        moved = to_first @ pose
        moved[:3, 3] = reference[0][:3, 3] + scale * (moved[:3, 3] - reference[0][:3, 3])
        out.append(moved)
    return np.stack(out)
