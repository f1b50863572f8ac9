"""Meshes from a fused TSDF volume (scikit-image's marching cubes), PLY files, and mesh metrics.

Metrics follow the protocol of TransformerFusion / NeuralRecon / SimpleRecon: points sampled
uniformly (by area) on both meshes; accuracy = mean distance from the predicted mesh's points to
the reference, completeness = mean distance from the reference's points to the prediction,
Chamfer = their mean; precision / recall = % of points within the threshold (5 cm) of the other
mesh, F-score their harmonic mean. As TransformerFusion's evaluation (the script SimpleRecon
uses), distances are capped at 1 m and, given the reference's volume, the predicted points that
lie where the reference never looked (`observed_points`: not every one of the 8 voxel centres
around the point observed, free or near a surface, by a reference depth map) are left out of
accuracy and precision: a prediction is not penalised for surface the reference could not see
(holes in the GT depth, space behind its surfaces, outside its views).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxmvd.fusion.tsdf import VolumeSpec

F_SCORE_THRESHOLD = 0.05  # metres (the protocol's 5 cm)
# A voxel is meshed where its weight is that of at least one typical observation: one pixel for
# uniform weights (any observation: Open3D's rule), one pixel of the median sigma for sigma
# weights (`pixel_weights` scales them so). Without it a lone unsure pixel still draws a
# surface where nothing else looked, and sigma weighting could only re-weight overlaps.
MIN_MESH_WEIGHT = 1.0
MESH_SAMPLES = 200_000
MAX_DISTANCE = 1.0  # metres: the protocol's cap on each point's distance


def extract_mesh(volume: dict, spec: VolumeSpec, min_weight: float = MIN_MESH_WEIGHT
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices [V, 3] world, faces [F, 3] int32, colours [V, 3] uint8) of the TSDF's zero level
    set, only between voxels observed with a weight of at least `min_weight` (and > 0); empty
    arrays when there is none."""
    from skimage.measure import marching_cubes

    tsdf = np.asarray(volume["tsdf"], np.float32)
    weight = np.asarray(volume["weight"])
    seen = (weight > 0) & (weight >= min_weight)
    empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8))
    if min(tsdf.shape) < 2 or not seen.any() or tsdf[seen].min() > 0 or tsdf[seen].max() < 0:
        return empty
    # Only cubes whose 8 corners were all observed (as Open3D): a cube that reaches into unseen
    # space would close every surface at the edge of what was seen. scikit-image runs the cube
    # from i - 1 to i where the mask holds at i (its last corner).
    nx, ny, nz = seen.shape
    cube = seen.copy()
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                shifted = np.zeros_like(seen)
                shifted[dx:, dy:, dz:] = seen[:nx - dx, :ny - dy, :nz - dz]
                cube &= shifted
    if not cube.any():
        return empty
    verts, faces, _, _ = marching_cubes(np.where(seen, tsdf, 1.0), level=0.0, mask=cube)
    if len(faces) == 0:
        return empty
    colour = np.asarray(volume["colour"], np.float32)
    index = np.clip(np.round(verts).astype(int), 0, np.asarray(tsdf.shape) - 1)
    colours = np.clip(np.round(colour[index[:, 0], index[:, 1], index[:, 2]]), 0, 255).astype(np.uint8)
    world = np.asarray(spec.origin, np.float32) + (verts.astype(np.float32) + 0.5) * np.float32(spec.voxel)
    return world, faces.astype(np.int32), colours


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray,
               colours: np.ndarray | None = None) -> Path:
    """A binary PLY triangle mesh (vertex colours when given)."""
    import os

    from plyfile import PlyData, PlyElement

    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if colours is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(vertices), dtype=fields)
    for i, axis in enumerate("xyz"):
        vertex[axis] = vertices[:, i]
    if colours is not None:
        for i, channel in enumerate(("red", "green", "blue")):
            vertex[channel] = colours[:, i]
    face = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = faces
    data = PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")], text=False,
                   byte_order="<")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    data.write(str(tmp))
    os.replace(tmp, path)  # a killed run never leaves half a mesh
    return path


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3], faces [F, 3]) of a PLY triangle mesh."""
    from plyfile import PlyData

    data = PlyData.read(str(path))
    v = data["vertex"]
    vertices = np.stack([v["x"], v["y"], v["z"]], axis=-1).astype(np.float64)
    faces = (np.stack(data["face"]["vertex_indices"]).astype(np.int64) if len(data["face"])
             else np.zeros((0, 3), np.int64))
    return vertices, faces


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int = MESH_SAMPLES,
                   seed: int = 0) -> np.ndarray:
    """`count` points [count, 3] uniformly on the mesh's surface (triangles by area)."""
    if len(faces) == 0:
        return np.zeros((0, 3))
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    if area.sum() <= 0:
        return tri[:, 0]
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(faces), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    a, b, c = tri[pick, 0], tri[pick, 1], tri[pick, 2]
    return (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c


def observed_points(points: np.ndarray, weight: np.ndarray, spec: VolumeSpec) -> np.ndarray:
    """[M] True where a point [M, 3] lies among 8 voxel centres that were all observed (weight > 0)
    in a volume `weight` [nx, ny, nz] of `spec`; False outside the volume (TransformerFusion's
    visibility: its trilinear interpolation of the observed mask is 1)."""
    grid = (np.asarray(points, np.float64) - np.asarray(spec.origin)) / spec.voxel - 0.5
    low = np.floor(grid).astype(np.int64)
    seen = np.asarray(weight) > 0
    shape = np.asarray(seen.shape)
    ok = np.all((low >= 0) & (low + 1 < shape), axis=1)
    for corner in np.ndindex(2, 2, 2):
        index = np.clip(low + corner, 0, shape - 1)
        ok &= seen[index[:, 0], index[:, 1], index[:, 2]]
    return ok


def mesh_metrics(pred: tuple[np.ndarray, np.ndarray], ref: tuple[np.ndarray, np.ndarray],
                 threshold: float = F_SCORE_THRESHOLD, count: int = MESH_SAMPLES, seed: int = 0,
                 observed=None, max_distance: float | None = MAX_DISTANCE) -> dict:
    """Accuracy, completeness, Chamfer (metres), precision, recall, F-score (%) of a predicted
    mesh (vertices, faces) against a reference one (module docstring). `observed`: (weight, spec)
    of the reference's volume, to leave out predicted points where it never looked (when every
    one is there, all are kept, as the protocol); `max_distance` caps each distance (None: no
    cap). A mesh with no surface scores the cap (or infinity) and 0 %."""
    return scores_of(surface_distances(pred, ref, count, seed), threshold, observed, max_distance)


def surface_distances(pred, ref, count: int = MESH_SAMPLES, seed: int = 0):
    """(predicted points [M, 3], each one's distance to the reference, each reference point's to
    the prediction) of points sampled on both meshes; M = 0 when the prediction has no surface.
    One sampling and one pair of KD-tree queries serve every scoring (`scores_of`)."""
    from scipy.spatial import cKDTree

    p = sample_surface(*pred, count, seed)
    r = sample_surface(*ref, count, seed + 1)
    if len(r) == 0:
        raise ValueError("the reference mesh has no surface")
    if len(p) == 0:
        return p, np.zeros(0), np.zeros(0)
    return p, cKDTree(r).query(p)[0], cKDTree(p).query(r)[0]


def scores_of(distances, threshold: float = F_SCORE_THRESHOLD, observed=None,
              max_distance: float | None = MAX_DISTANCE) -> dict:
    """`mesh_metrics` of `surface_distances`' output (the same arguments)."""
    p, to_ref, to_pred = distances
    if len(p) == 0:
        worst = float("inf") if max_distance is None else float(max_distance)
        return {"accuracy": worst, "completeness": worst, "chamfer": worst,
                "precision": 0.0, "recall": 0.0, "f_score": 0.0}
    if observed is not None:
        keep = observed_points(p, *observed)
        to_ref = to_ref[keep] if keep.any() else to_ref
    if max_distance is not None:
        to_ref, to_pred = np.minimum(to_ref, max_distance), np.minimum(to_pred, max_distance)
    precision = 100.0 * float(np.mean(to_ref < threshold))
    recall = 100.0 * float(np.mean(to_pred < threshold))
    f_score = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    accuracy, completeness = float(np.mean(to_ref)), float(np.mean(to_pred))
    return {"accuracy": accuracy, "completeness": completeness, "chamfer": 0.5 * (accuracy + completeness),
            "precision": precision, "recall": recall, "f_score": f_score}
