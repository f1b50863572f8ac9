"""Geometry: round trips, exact triangulation on noise-free scenes, gradients, frame selection."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxmvd import geometry as G

H, W = 24, 32
K = np.array([[30.0, 0.0, 15.7], [0.0, 31.0, 11.2], [0.0, 0.0, 1.0]])


def random_pose(rng, rot_scale=0.1, trans_scale=0.2):
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * rot_scale).as_matrix()
    pose[:3, 3] = rng.normal(size=3) * trans_scale
    return pose


def random_scene(seed, batch=(), views=4):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.8, 6.0, batch + (H, W)).astype(np.float32)
    rel = np.stack([random_pose(rng) for _ in range(int(np.prod(batch, dtype=int)) * views)])
    rel = rel.reshape(batch + (views, 4, 4)).astype(np.float32)
    k = np.broadcast_to(K, batch + (3, 3)).astype(np.float32)
    return jnp.asarray(depth), jnp.asarray(k), jnp.asarray(rel)


def induced_flows(depth, k, rel):
    return G.flow_from_depth(depth[..., None, :, :], k[..., None, :, :], rel)


def reference_triangulate_f64(flows, k, rel, lo=0.1, hi=10.0):
    """Independent float64 NumPy transcription of REFERENCE §2.3 (with its +1e-30 / +1e-12)."""
    flows, k, rel = (np.asarray(x, np.float64) for x in (flows, k, rel))
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    beta = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    hs, zs, es = [], [], []
    for f, t in zip(flows, rel):
        a = beta @ t[:3, :3].T
        b = np.stack([(u + f[..., 0] - cx) / fx, (v + f[..., 1] - cy) / fy, np.ones_like(u)], -1)
        b /= np.linalg.norm(b, axis=-1, keepdims=True)
        s, r = np.cross(b, a), np.cross(b, np.broadcast_to(t[:3, 3], b.shape))
        hk = np.sum(s * s, -1)
        zk = -np.sum(s * r, -1) / (hk + 1e-30)
        ek = np.sum(r * r, -1) - hk * zk**2
        bad = (zk <= lo) | (zk >= hi)
        hk, zk, ek = np.where(bad, 0, hk), np.where(bad, 0, zk), np.where(bad, 0, ek)
        hs.append(hk), zs.append(zk), es.append(ek)
    hs, zs, es = map(np.stack, (hs, zs, es))
    hsum = hs.sum(0)
    z = (hs * zs).sum(0) / (hsum + 1e-12)
    res = np.sqrt(np.maximum(0, (hs * (z - zs) ** 2 + es).sum(0)))
    return z, res, np.sqrt(hsum)


def test_project_backproject_round_trip():
    depth, k, _ = random_scene(0)
    points = G.backproject(depth, k)
    uv, in_front = G.project(points, k[None, None])
    np.testing.assert_allclose(uv, G.pixel_grid(H, W), atol=1e-4)
    assert bool(in_front.all())


def test_relative_pose_maps_reference_into_view():
    rng = np.random.default_rng(1)
    t_ref, t_view = random_pose(rng, 1.0, 2.0), random_pose(rng, 1.0, 2.0)
    rel = np.asarray(G.relative_pose(jnp.asarray(t_ref), jnp.asarray(t_view)))
    np.testing.assert_allclose(rel, np.linalg.inv(t_view) @ t_ref, atol=1e-5)
    x_ref = np.array([0.3, -0.2, 2.0, 1.0])
    np.testing.assert_allclose(rel @ x_ref, np.linalg.inv(t_view) @ (t_ref @ x_ref), atol=1e-5)


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_triangulate_recovers_depth_exactly(batch):
    depth, k, rel = random_scene(2, batch)
    flows = induced_flows(depth, k, rel)
    tri = jax.jit(G.triangulate)(flows, k, rel)
    assert tri.depth.shape == batch + (H, W)
    rel_err = jnp.abs(tri.depth - depth) / depth
    assert float(rel_err.max()) < 1e-4
    assert float(tri.residual.max()) < 1e-4 * float(jnp.abs(rel[..., :3, 3]).max())
    nojit = G.triangulate(flows, k, rel)
    for a, b in zip(tri, nojit):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_triangulate_matches_float64_reference_with_noise():
    depth, k, rel = random_scene(3)
    rng = np.random.default_rng(3)
    flows = induced_flows(depth, k, rel) + rng.normal(size=(4, H, W, 2)).astype(np.float32)
    ours = G.triangulate(flows, k, rel)
    ref = reference_triangulate_f64(flows, k, rel)
    np.testing.assert_allclose(ours.depth, ref[0], rtol=2e-4, atol=1e-4)
    np.testing.assert_allclose(ours.residual, ref[1], rtol=2e-3, atol=1e-4)
    np.testing.assert_allclose(ours.sqrt_hessian, ref[2], rtol=1e-4, atol=1e-6)


def test_validity_gate_and_invalid_pixels():
    depth, k, rel = random_scene(4)
    depth = depth.at[:4].set(12.0).at[4:8].set(0.05)  # outside (0.1, 10)
    tri = G.triangulate(induced_flows(depth, k, rel), k, rel)
    assert float(jnp.abs(tri.depth[:8]).max()) == 0.0
    assert float(jnp.abs(tri.sqrt_hessian[:8]).max()) == 0.0
    assert float(tri.depth[8:].min()) > 0.5


def test_zero_baseline_gives_zero_hessian_and_finite_gradients():
    depth, k, rel = random_scene(5)
    rel = rel.at[..., :3, 3].set(0.0)  # pure rotation: no parallax
    flows = induced_flows(depth, k, rel)

    def total(f):
        return sum(jnp.sum(x) for x in G.triangulate(f, k, rel))

    tri = G.triangulate(flows, k, rel)
    assert float(tri.sqrt_hessian.max()) < 1e-3
    grads = jax.grad(total)(flows)
    assert bool(jnp.isfinite(grads).all())


@pytest.mark.parametrize("case", ["identity_poses", "zero_flow", "all_invalid", "behind_camera"])
def test_finite_gradients_at_degenerate_input(case):
    depth, k, rel = random_scene(6)
    flows = induced_flows(depth, k, rel)
    if case == "identity_poses":
        rel = jnp.broadcast_to(jnp.eye(4), rel.shape)
    elif case == "zero_flow":
        flows = jnp.zeros_like(flows)
    elif case == "all_invalid":
        flows = induced_flows(depth * 0 + 50.0, k, rel)  # every view's depth beyond 10 m
    elif case == "behind_camera":
        rel = rel.at[..., 2, 3].set(-20.0)

    def total(f, p):
        t = G.triangulate(f, k, p)
        return jnp.sum(t.depth) + jnp.sum(t.residual) + jnp.sum(t.sqrt_hessian)

    g_flow, g_pose = jax.grad(total, argnums=(0, 1))(flows, rel)
    assert bool(jnp.isfinite(g_flow).all()) and bool(jnp.isfinite(g_pose).all())
    assert bool(all(jnp.isfinite(x).all() for x in G.triangulate(flows, k, rel)))


def test_triangulate_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        depth, k, rel = random_scene(7)
        depth, k, rel = (x.astype(jnp.float64) for x in (depth, k, rel))
        rng = np.random.default_rng(7)
        flows = induced_flows(depth, k, rel) + 0.3 * rng.normal(size=(4, H, W, 2))
        weights = [jnp.asarray(rng.normal(size=(H, W))) for _ in range(3)]

        def objective(f):
            t = G.triangulate(f, k, rel)
            return sum(jnp.sum(w * x) for w, x in zip(weights, t))

        grad = jax.grad(objective)(flows)
        for _ in range(5):
            direction = jnp.asarray(rng.normal(size=flows.shape))
            eps = 1e-5
            fd = (objective(flows + eps * direction) - objective(flows - eps * direction)) / (2 * eps)
            np.testing.assert_allclose(jnp.vdot(grad, direction), fd, rtol=1e-5)


def test_flow_from_depth_marks_invalid_and_behind():
    depth, k, rel = random_scene(8)
    depth = depth.at[0, 0].set(0.0)
    behind = jnp.eye(4).at[2, 3].set(-100.0)
    flow, valid = G.flow_from_depth(depth, k, behind, return_valid=True)
    assert not bool(valid.any())
    assert float(jnp.abs(flow).max()) == 0.0
    flow, valid = G.flow_from_depth(depth, k, rel[0], return_valid=True)
    assert not bool(valid[0, 0]) and bool(valid[1:].all())


def test_residual_at_depth_zero_at_truth():
    depth, k, rel = random_scene(9)
    flows = induced_flows(depth, k, rel)
    assert float(G.residual_at_depth(depth, flows, k, rel).max()) < 1e-8
    assert float(G.residual_at_depth(depth * 1.1, flows, k, rel).min()) > 0


def test_normals_of_a_plane():
    # Plane n . X = d with n facing the camera: z = d / (n . K^-1 [u v 1]).
    n = np.array([0.2, -0.3, -1.0]) / np.linalg.norm([0.2, -0.3, -1.0])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    depth = -2.0 / (rays @ n)
    normals = np.asarray(G.normals_from_depth(jnp.asarray(depth, jnp.float32), jnp.asarray(K, jnp.float32)))
    np.testing.assert_allclose(normals[1:-1, 1:-1], np.broadcast_to(n, (H - 2, W - 2, 3)), atol=1e-3)
    assert np.all(normals[0] == 0)


def _walk_poses(steps):
    poses, pose = [], np.eye(4)
    for dx, angle in steps:
        pose = pose.copy()
        pose[0, 3] += dx
        pose[:3, :3] = Rotation.from_rotvec([0, angle, 0]).as_matrix() @ pose[:3, :3]
        poses.append(pose)
    return np.stack(poses)


def test_select_frames_fixed_and_mirror():
    poses = _walk_poses([(0.01, 0.0)] * 30)
    assert G.select_frames(poses, 15) == [5, 10, 20, 25]
    assert G.select_frames(poses, 2) == [12, 7, 7, 12]  # both negative offsets mirrored
    assert G.select_frames(poses, 27, offsets=(-5, 5)) == [22, 22]
    with pytest.raises(IndexError, match="neither frame"):
        G.select_frames(poses[:8], 4, offsets=(-10, 10))


def test_select_frames_adaptive_thresholds():
    # 3 cm per frame: distance to the last taken frame exceeds 8 cm every 3rd frame.
    poses = _walk_poses([(0.03, 0.0)] * 40)
    assert G.select_frames(poses, 20, policy="adaptive") == [14, 17, 23, 26]
    # Rotation alone: 0.04 rad per frame exceeds 0.1 rad every 3rd frame.
    poses = _walk_poses([(0.0, 0.04)] * 40)
    assert G.select_frames(poses, 20, policy="adaptive") == [14, 17, 23, 26]
    # Near the start the past has one qualifying frame: the future fills the remainder.
    poses = _walk_poses([(0.03, 0.0)] * 40)
    assert G.select_frames(poses, 3, policy="adaptive") == [0, 6, 9, 12]
    # Odd counts: the future gets the extra frame.
    assert G.select_frames(poses, 20, policy="adaptive", num_views=3) == [17, 23, 26]
    # A static camera has no qualifying frame.
    assert G.select_frames(_walk_poses([(0.0, 0.0)] * 10), 5, policy="adaptive") == []


def test_normals_wider_stencil_and_holes():
    n = np.array([0.2, -0.3, -1.0]) / np.linalg.norm([0.2, -0.3, -1.0])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    depth = (-2.0 / (rays @ n)).astype(np.float32)
    depth[10, 10] = 0.0  # a hole: every pixel whose stencil touches it is undefined
    normals = np.asarray(G.normals_from_depth(jnp.asarray(depth), jnp.asarray(K, jnp.float32), step=3))
    assert np.all(normals[:3] == 0) and np.all(normals[:, -3:] == 0)
    assert np.all(normals[10, 7] == 0) and np.all(normals[13, 10] == 0) and np.all(normals[10, 10] == 0)
    ok = np.abs(normals).sum(-1) > 0
    assert ok[10, 6] and ok[11, 11]
    np.testing.assert_allclose(normals[ok], np.broadcast_to(n, (ok.sum(), 3)), atol=1e-3)
    with pytest.raises(ValueError, match="step"):
        G.normals_from_depth(jnp.asarray(depth), jnp.asarray(K, jnp.float32), step=0)


def test_a_scaled_world_triangulates_to_the_scaled_example():
    """Scale augmentation is exact: triangulating the same flows with translations times s gives
    scale_example's depth, residual and sqrt Hessian (in float64, where no round-off hides it;
    no view crossing the depth gate at this noise)."""
    from jaxmvd.train.data import scale_example

    depth, k, rel = random_scene(5)
    rng = np.random.default_rng(5)
    # 0.05 px of noise: every view's depth stays near the truth (0.8-6 m), inside the gate at 1.25x
    flows = induced_flows(depth, k, rel) + 0.05 * rng.normal(size=(4, H, W, 2)).astype(np.float32)
    z, res, sqrt_h = reference_triangulate_f64(flows, k, rel)
    example = {"tri_depth": z[..., None], "confidence": np.stack([res, sqrt_h], -1),
               "gt_depth": np.asarray(depth, np.float64), "image": np.zeros((H, W, 3), np.float32)}
    s = 1.25
    scaled_rel = np.array(rel, np.float64)
    scaled_rel[..., :3, 3] *= s
    again = reference_triangulate_f64(flows, k, scaled_rel)
    ours = scale_example(example, s)
    assert (z > 0).all() and res.max() > 1e-3
    mine = (ours["tri_depth"][..., 0], ours["confidence"][..., 0], ours["confidence"][..., 1])
    for x, y in zip(mine, again):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)  # (scale_example returns float32)
    np.testing.assert_allclose(ours["gt_depth"], s * np.asarray(depth), rtol=1e-6)
    assert ours["image"] is example["image"]
    # Depths the gate would drop leave the example as pixels without triangulation.
    far = scale_example(example, 3.0)
    out = z * 3.0 >= 10
    assert out.any() and np.all(far["tri_depth"][..., 0][out] == 0) and np.all(far["confidence"][out] == 0)
