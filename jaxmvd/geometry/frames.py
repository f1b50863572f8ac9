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


# The `baseline` policy: each side's views with a baseline over the scene depth near
# BASELINE_RATIO (within a factor BASELINE_BAND; else the num_views // 2 nearest), none rotated
# more than MAX_VIEW_ROTATION from the keyframe (overlap), none farther than MAX_VIEW_OFFSET
# frames. Chosen on the sweeps of docs/results/views.md.
BASELINE_RATIO = 0.02
BASELINE_BAND = 2.0
MAX_VIEW_ROTATION = 0.5  # radians, about 29 degrees
MAX_VIEW_OFFSET = 200
POLICIES = ("fixed", "adaptive", "baseline")


def _by_baseline(cam_to_world: np.ndarray, ref: int, step: int, scene_depth: float, ratio: float,
                 max_rotation: float, max_offset: int, need: int = 1) -> list[int]:
    """One side's frames, nearest (in log) to the target baseline / scene depth first: those
    within BASELINE_BAND of it, or the `need` nearest when none is (a fast camera: even the
    neighbours are beyond the band)."""
    candidates = []  # (|log(ratio / target)|, index)
    index = ref + step
    while 0 <= index < len(cam_to_world) and abs(index - ref) <= max_offset:
        angle, dist = pose_distance(cam_to_world[ref], cam_to_world[index])
        if angle > max_rotation:
            break
        if dist > 0:
            candidates.append((abs(np.log(dist / scene_depth / ratio)), index))
        if dist / scene_depth > BASELINE_BAND * ratio and len(candidates) >= need:
            break
        index += step
    candidates.sort()
    inside = [i for off, i in candidates if off <= np.log(BASELINE_BAND)]
    return inside or [i for _, i in candidates[:need]]


def select_frames(
    cam_to_world,
    ref: int,
    policy: str = "fixed",
    offsets: Sequence[int] = (-10, -5, 5, 10),
    num_views: int = 4,
    t_r: float = 0.1,
    t_d: float = 0.08,
    scene_depth: float | None = None,
    ratio: float = BASELINE_RATIO,
    max_rotation: float = MAX_VIEW_ROTATION,
    max_offset: int = MAX_VIEW_OFFSET,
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

    policy="baseline" (scale-free; needs `scene_depth`, e.g. `jaxmvd.pipeline.views.scene_depth`):
    on each side the frames whose camera-centre distance to the keyframe over the scene depth is
    nearest (in log) to `ratio`, num_views // 2 per side (the rest from the other side where one
    runs short), only those within a factor BASELINE_BAND of it (or the num_views // 2 nearest,
    where none is), none rotated more than `max_rotation` from the keyframe or farther than
    `max_offset` frames. A 30 Hz recording then gets views tens of frames away, a fast camera
    its nearest neighbours. Ascending order; fewer than num_views where no more frames fit.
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

    if policy == "baseline":
        if scene_depth is None or not np.isfinite(scene_depth) or scene_depth <= 0:
            raise ValueError(f"the baseline policy needs a scene depth > 0, got {scene_depth!r}")
        per_side = num_views // 2
        sides = [_by_baseline(cam_to_world, ref, step, scene_depth, ratio, max_rotation, max_offset,
                              max(per_side, 1)) for step in (-1, 1)]
        past, future = sides
        n_past = min(len(past), per_side)
        n_future = min(len(future), num_views - n_past)
        n_past = min(len(past), num_views - n_future)
        return sorted(set(past[:n_past] + future[:n_future]))

    raise ValueError(f"unknown frame-selection policy {policy!r} (use one of {POLICIES})")
