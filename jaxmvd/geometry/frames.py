"""Choosing the neighbour frames of a keyframe (REFERENCE §2.4, paper Sec. III-A)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def pose_distance(cam_to_world_a: np.ndarray, cam_to_world_b: np.ndarray) -> tuple[float, float]:
    """(rotation angle in radians, camera-centre distance in metres) between two poses."""
    rel = np.linalg.inv(cam_to_world_a) @ cam_to_world_b
    cos = np.clip((np.trace(rel[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.arccos(cos)), float(np.linalg.norm(cam_to_world_a[:3, 3] - cam_to_world_b[:3, 3]))


def _walk(cam_to_world: np.ndarray, ref: int, step: int, t_r: float, t_d: float) -> list[int]:
    """Frames in one direction, each taken when it moved past a threshold from the last taken."""
    taken, last = [], ref
    index = ref + step
    while 0 <= index < len(cam_to_world):
        angle, dist = pose_distance(cam_to_world[last], cam_to_world[index])
        if angle > t_r or dist > t_d:
            taken.append(index)
            last = index
        index += step
    return taken


def select_frames(
    cam_to_world,
    ref: int,
    policy: str = "fixed",
    offsets: Sequence[int] = (-10, -5, 5, 10),
    num_views: int = 4,
    t_r: float = 0.1,
    t_d: float = 0.08,
) -> list[int]:
    """Indices (into `cam_to_world`, [N, 4, 4]) of the neighbour frames of keyframe `ref`.

    policy="fixed": ref + offset for each offset, in the given order; an index outside the
    sequence falls back to the mirrored ref - offset (the reference's rule), and an error is
    raised when neither exists.

    policy="adaptive" (paper, t_r = 0.1 rad, t_d = 0.08 m): walking outwards from the keyframe
    in each direction, a frame is taken only if its rotation angle or its camera-centre distance
    to the previously taken frame of that direction (the keyframe first) exceeds t_r or t_d.
    num_views // 2 frames come from the past and the rest from the future, the nearest taken
    ones first; a side with too few frames leaves its share to the other. Returned in
    ascending order; fewer than num_views only when the sequence has no more qualifying frames.
    """
    cam_to_world = np.asarray(cam_to_world, dtype=np.float64)
    n = len(cam_to_world)
    if cam_to_world.shape[1:] != (4, 4):
        raise ValueError(f"cam_to_world must be [N, 4, 4], got {cam_to_world.shape}")
    if not 0 <= ref < n:
        raise IndexError(f"keyframe {ref} outside a sequence of {n} frames")

    if policy == "fixed":
        chosen = []
        for offset in offsets:
            if offset == 0:
                raise ValueError("offset 0 selects the keyframe itself (zero parallax)")
            for index in (ref + offset, ref - offset):
                if 0 <= index < n:
                    chosen.append(index)
                    break
            else:
                raise IndexError(
                    f"keyframe {ref}: neither frame {ref + offset} nor its mirror {ref - offset} "
                    f"exists in a sequence of {n} frames"
                )
        return chosen

    if policy == "adaptive":
        past = _walk(cam_to_world, ref, -1, t_r, t_d)
        future = _walk(cam_to_world, ref, +1, t_r, t_d)
        n_past = min(len(past), num_views // 2)
        n_future = min(len(future), num_views - n_past)
        n_past = min(len(past), num_views - n_future)
        return sorted(past[:n_past] + future[:n_future])

    raise ValueError(f"unknown frame-selection policy {policy!r} (use 'fixed' or 'adaptive')")
