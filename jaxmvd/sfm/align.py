"""Camera paths compared up to a similarity: Umeyama's Sim(3) alignment and the absolute
trajectory error (ATE), as evo's `evo_ape --align --correct_scale` computes them."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Sim3(NamedTuple):
    """x -> scale * rotation @ x + translation."""

    scale: float
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def apply_poses(self, cam_to_world: np.ndarray) -> np.ndarray:
        """Camera-to-world poses [N, 4, 4] moved by the similarity (their rotation turned, their
        centre mapped): the same cameras in the target frame, translations in its units."""
        out = np.array(cam_to_world, np.float64, copy=True)
        out[:, :3, :3] = self.rotation @ out[:, :3, :3]
        out[:, :3, 3] = self.apply(out[:, :3, 3])
        return out


def umeyama(source: np.ndarray, target: np.ndarray) -> Sim3:
    """The least-squares similarity mapping points `source` [N, 3] onto `target` [N, 3]
    (Umeyama 1991); a ValueError when fewer than 3 points, or all on one line."""
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"point sets must both be [N, 3], got {source.shape} and {target.shape}")
    if len(source) < 3:
        raise ValueError(f"a similarity needs at least 3 points, got {len(source)}")
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    var_s = np.mean(np.sum(xs ** 2, axis=1))
    cov = xt.T @ xs / len(source)
    u, d, vt = np.linalg.svd(cov)
    if var_s <= 0 or d[1] < 1e-12 * max(d[0], 1e-300):  # guard: a line or a point fixes no rotation
        raise ValueError("the camera centres lie on one line (or one point): no similarity is defined")
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / var_s)
    return Sim3(scale, rotation, mu_t - scale * rotation @ mu_s)


def path_length(centres: np.ndarray) -> float:
    """Length of the polyline through the camera centres [N, 3], in their units."""
    return float(np.sum(np.linalg.norm(np.diff(np.asarray(centres), axis=0), axis=1)))


def trajectory_error(estimated: np.ndarray, reference: np.ndarray) -> dict:
    """ATE of camera-to-world poses `estimated` [N, 4, 4] against `reference` [N, 4, 4] (the same
    frames) after the Sim(3) that best aligns the camera centres: RMSE of the centres (reference
    units), as % of the reference path length, the max; the median error of the rotation between
    consecutive frames (degrees; independent of the alignment, whose rotation a nearly straight
    path leaves loose about its direction); and the similarity itself."""
    estimated, reference = np.asarray(estimated, np.float64), np.asarray(reference, np.float64)
    est_c, ref_c = estimated[:, :3, 3], reference[:, :3, 3]
    sim = umeyama(est_c, ref_c)
    err = np.linalg.norm(sim.apply(est_c) - ref_c, axis=1)
    step = lambda p: np.einsum("nji,njk->nik", p[:-1, :3, :3], p[1:, :3, :3])  # noqa: E731  R_i^T R_i+1
    rel = np.einsum("nji,njk->nik", step(estimated), step(reference))
    # The nearest rotation first (a file's rounding leaves rel slightly off SO(3), which pushes the
    # trace past 3 and arccos to 0 for small errors), then the angle from |R - I|_F = 2 sqrt 2 sin(a/2),
    # exact for small angles where arccos of the trace loses them.
    u, _, vt = np.linalg.svd(rel)
    rel = u @ vt
    rel = np.where((np.linalg.det(rel) < 0)[:, None, None], u @ np.diag([1.0, 1.0, -1.0]) @ vt, rel)
    chord = np.linalg.norm(rel - np.eye(3), axis=(1, 2)) / (2 * np.sqrt(2))
    angles = np.degrees(2 * np.arcsin(np.clip(chord, 0.0, 1.0)))
    length = path_length(ref_c)
    rmse = float(np.sqrt(np.mean(err ** 2)))
    return {"ate_rmse": rmse, "ate_pct_of_path": 100 * rmse / length if length > 0 else float("nan"),
            "ate_max": float(err.max()), "rpe_rotation_median_deg": float(np.median(angles)),
            "path_length": length, "frames": len(err), "scale": sim.scale, "sim3": sim}
