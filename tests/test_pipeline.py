"""The pipeline module: flow sources with validity, DRN inputs, the jitted refiner, the baseline."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_init

from jaxmvd.data import EMBEDDED_SAMPLE, SyntheticSequence, build_sample, open_sequence
from jaxmvd.geometry import select_frames, triangulate
from jaxmvd.models import DRN
from jaxmvd.pipeline import (
    DEPTH_RANGE,
    FLOW_SOURCES,
    classical_baseline,
    compute_flows,
    drn_inputs,
    inference_outputs,
    keep_triangulation,
    keyframe_normals,
    make_ensemble_refiner,
    make_refiner,
    post_settings,
    triangulate_sample,
    triangulation_error,
)
from jaxmvd.pipeline.baseline import weighted_median_filter
from jaxmvd.pipeline.keyframe import add_triangulation_error, sigma_metres
from jaxmvd.train.data import batch_indices, flip_horizontally


@pytest.fixture(scope="module")
def embedded():
    return open_sequence(EMBEDDED_SAMPLE)


@pytest.mark.parametrize("offsets", [(-2, -1, 1, 2), (-10, -5, 5, 10)])
def test_gt_flow_recovers_gt_depth_exactly(embedded, offsets):
    for ref in (20, 100, 180):
        sample = build_sample(embedded, ref, select_frames(embedded.cam_to_world, ref, "fixed", offsets))
        flows, valid = compute_flows(sample, "gt")
        assert flows.shape == (4, 240, 320, 2) and valid.shape == (4, 240, 320) and valid.dtype == bool
        tri = triangulate_sample(sample, flows, valid)
        gt = sample["gt_depth"]
        scored = (gt > 0) & (tri.depth > 0)
        assert scored.sum() > 0.9 * (gt > 0).sum()
        rel = np.abs(np.asarray(tri.depth) - gt)[scored] / gt[scored]
        assert rel.max() < 1e-3, (ref, rel.max())


def test_invalid_gt_flow_would_corrupt_the_triangulation(embedded):
    """The mask matters: at wide baselines some GT-depth points fall behind a view camera, and
    their zero flow triangulated as a match gives wrong depths."""
    worst = 0.0
    for ref in range(10, 190, 10):
        views = select_frames(embedded.cam_to_world, ref, "fixed", (-10, -5, 5, 10))
        sample = build_sample(embedded, ref, views)
        flows, valid = compute_flows(sample, "gt")
        if valid[:, sample["gt_depth"] > 0].all():
            continue
        unmasked = triangulate(jnp.asarray(flows), sample["K"], sample["rel_poses"])
        gt = sample["gt_depth"]
        scored = (gt > 0) & (np.asarray(unmasked.depth) > 0)
        worst = max(worst, float((np.abs(np.asarray(unmasked.depth) - gt)[scored] / gt[scored]).max()))
    assert worst > 1e-2


def test_flow_sources_registry():
    assert set(FLOW_SOURCES) == {"gt", "dis", "dis_rot", "raft", "raft_flip"}
    seq = SyntheticSequence(num_frames=5, size=(64, 96), seed=1)
    sample = build_sample(seq, 2, [0, 4], (64, 96))
    flows, valid = compute_flows(sample, "dis")
    assert flows.shape == (2, 64, 96, 2) and valid.all()
    with pytest.raises(ValueError, match="RAFT network"):
        compute_flows(sample, "raft")
    with pytest.raises(ValueError, match="unknown flow source"):
        compute_flows(sample, "farneback")


def _synthetic_sample(size=(64, 64)):
    seq = SyntheticSequence(num_frames=6, size=size, seed=3)
    return build_sample(seq, 2, [0, 1, 3, 4], size)


def test_drn_inputs_equal_the_hand_built_ones():
    sample = _synthetic_sample()
    flows, valid = compute_flows(sample, "gt")
    tri = triangulate_sample(sample, flows, valid)
    normals = keyframe_normals("tri_depth", jnp.asarray(sample["images"][0] / 255.0), tri.depth,
                               jnp.asarray(sample["K"]))
    x = drn_inputs(sample, tri, normals)
    # As tests/test_drn.py builds them: image in [0, 1], depth [.., 1], confidence [residual, sqrt H].
    np.testing.assert_array_equal(x["image"], sample["images"][0] / 255.0)
    np.testing.assert_array_equal(x["tri_depth"], np.asarray(tri.depth)[..., None])
    np.testing.assert_array_equal(x["confidence"][..., 0], tri.residual)
    np.testing.assert_array_equal(x["confidence"][..., 1], tri.sqrt_hessian)
    np.testing.assert_array_equal(x["gt_depth"], sample["gt_depth"])
    assert x["normals"].shape == (64, 64, 3)


def test_refiner_is_the_chain_of_stages():
    sample = _synthetic_sample()
    flows, valid = compute_flows(sample, "gt")
    model = DRN(irm="surrogate", iterations=2, config="tiny")
    tri = triangulate_sample(sample, flows, valid)
    normals = keyframe_normals("tri_depth", jnp.asarray(sample["images"][None, 0] / 255.0), tri.depth[None],
                               jnp.asarray(sample["K"])[None])
    x = drn_inputs({k: v[None] for k, v in sample.items()}, jax.tree.map(lambda a: a[None], tri), normals)
    variables = jit_init(model, jax.random.key(0), x["image"], x["normals"], x["tri_depth"], x["confidence"])
    apply = jax.jit(model.apply)
    expected = apply(variables, x["image"], x["normals"], x["tri_depth"], x["confidence"])
    refine = make_refiner(model, variables, "tri_depth")
    out = refine(sample["images"][None], flows[None], valid[None], sample["K"][None],
                 sample["rel_poses"][None])
    assert out["depth"].shape == (3, 1, 64, 64) and out["log_scale"].shape == (3, 1, 64, 64)
    # The linear head's depth, clipped to the triangulation's (metric) range inside the program.
    np.testing.assert_array_equal(out["depth_range"], np.float32([DEPTH_RANGE]))
    np.testing.assert_allclose(out["depth"], np.clip(expected["depth"][..., 0], *DEPTH_RANGE), rtol=1e-5,
                               atol=1e-5)
    np.testing.assert_allclose(out["tri_depth"][0], tri.depth, rtol=1e-6)
    # A second refiner of an equal model (an ensemble member) shares the jitted function, and
    # so its compilations, while its own variables give its own outputs.
    other = jit_init(model, jax.random.key(1), x["image"], x["normals"], x["tri_depth"], x["confidence"])
    refine_other = make_refiner(DRN(irm="surrogate", iterations=2, config="tiny"), other, "tri_depth")
    assert refine_other.jitted is refine.jitted
    out_other = refine_other(sample["images"][None], flows[None], valid[None], sample["K"][None],
                             sample["rel_poses"][None])
    expected_other = apply(other, x["image"], x["normals"], x["tri_depth"], x["confidence"])
    np.testing.assert_allclose(out_other["depth"], np.clip(expected_other["depth"][..., 0], *DEPTH_RANGE),
                               rtol=1e-5, atol=1e-5)
    assert not np.allclose(out_other["log_scale"], out["log_scale"])  # (random depths clip to 0.1 m)


def test_weighted_median_filter_and_hole_filling():
    depth = np.array([[1.0, 2.0, 3.0], [4.0, 0.0, 6.0], [7.0, 8.0, 9.0]], np.float32)
    weight = (depth > 0).astype(np.float32)
    out = weighted_median_filter(depth, weight, 3)
    # The centre hole takes the median of its 8 neighbours (lower median: 4).
    assert out[1, 1] == 4.0
    # A heavy weight wins.
    weight[0, 0] = 100.0
    assert weighted_median_filter(depth, weight, 3)[1, 1] == 1.0
    # No weight anywhere in a window: stays a hole.
    assert weighted_median_filter(np.zeros((3, 3), np.float32), np.zeros((3, 3), np.float32), 3).max() == 0
    base = classical_baseline(depth[None], np.ones_like(depth)[None], np.ones_like(depth)[None], 3, "uniform")
    assert base.shape == (1, 3, 3) and (base > 0).all()


def test_batch_order_is_a_pure_function_of_the_step():
    a = [batch_indices(s, 4, 10, seed=0) for s in range(5)]
    b = [batch_indices(s, 4, 10, seed=0) for s in range(5)]
    for (i, f), (j, g) in zip(a, b):
        np.testing.assert_array_equal(i, j)
        np.testing.assert_array_equal(f, g)
    # Each epoch (10 examples) visits every example once.
    first_epoch = np.concatenate([x[0] for x in a])[:10]
    assert sorted(first_epoch) == list(range(10))
    batch = {"normals": np.ones((2, 2, 3, 3), np.float32), "tri_depth": np.arange(12.0).reshape(2, 2, 3, 1)}
    out = flip_horizontally(batch, np.array([True, False]))
    np.testing.assert_array_equal(out["normals"][0, ..., 0], -1.0)
    np.testing.assert_array_equal(out["tri_depth"][0, :, :, 0], batch["tri_depth"][0, :, ::-1, 0])
    np.testing.assert_array_equal(out["tri_depth"][1], batch["tri_depth"][1])


def test_training_crops_are_windows_of_the_examples_chosen_by_the_step():
    """config.data.train_crop: every key of an example is cut at the same window, a uniform,
    in-bounds pure function of (seed, step), split over processes like the batch itself."""
    from jaxmvd.train.data import DRNBatches

    rng = np.random.default_rng(0)
    n, h, w = 6, 48, 64
    examples = {"image": rng.uniform(size=(n, h, w, 3)).astype(np.float32),
                "normals": rng.normal(size=(n, h, w, 3)).astype(np.float32),
                "tri_depth": rng.uniform(1, 2, (n, h, w, 1)).astype(np.float32),
                "confidence": rng.uniform(size=(n, h, w, 2)).astype(np.float32),
                "gt_depth": np.tile(np.arange(h * w, dtype=np.float32).reshape(1, h, w), (n, 1, 1))}
    batches = DRNBatches(examples, 4, seed=3, flip=False, crop=(16, 32))
    corners = set()
    for step in range(20):
        batch = batches(step)
        assert {k: v.shape[1:3] for k, v in batch.items()} == {k: (16, 32) for k in examples}
        indices, _ = batch_indices(step, 4, n, seed=3)
        for i, gt in enumerate(batch["gt_depth"]):  # gt_depth holds each pixel's flat index
            r, c = divmod(int(gt[0, 0]), w)
            assert 0 <= r <= h - 16 and 0 <= c <= w - 32
            corners.add((r, c))
            for key in ("image", "tri_depth"):
                np.testing.assert_array_equal(batch[key][i], examples[key][indices[i], r:r + 16, c:c + 32])
        np.testing.assert_array_equal(batches(step)["image"], batch["image"])  # pure function
    assert len(corners) > 40  # the windows move
    halves = [DRNBatches(examples, 4, 3, False, p, 2, crop=(16, 32))(7) for p in (0, 1)]
    np.testing.assert_array_equal(np.concatenate([x["image"] for x in halves]), batches(7)["image"])
    with pytest.raises(ValueError, match="does not fit"):
        DRNBatches(examples, 4, 0, crop=(64, 64))


def test_balanced_epochs_draw_every_range_equally_often():
    groups = np.array([0] * 3 + [1] * 9)  # a short range and a long one
    # One balanced epoch: 2 ranges x 9 = 18 draws = 3 steps of 6.
    picks = np.concatenate([batch_indices(s, 6, 12, seed=1, groups=groups)[0] for s in range(3)])
    counts = np.bincount(groups[picks], minlength=2)
    assert counts.tolist() == [9, 9]
    # The long range is visited once per epoch, the short one three times.
    assert sorted(picks[groups[picks] == 1]) == list(range(3, 12))
    assert np.bincount(picks[groups[picks] == 0]).tolist() == [3, 3, 3]
    # Pure function of the step; without groups the order is the plain permutation.
    again = np.concatenate([batch_indices(s, 6, 12, seed=1, groups=groups)[0] for s in range(3)])
    np.testing.assert_array_equal(picks, again)
    plain = np.concatenate([batch_indices(s, 5, 10, seed=0)[0] for s in range(2)])  # one epoch
    np.testing.assert_array_equal(plain, np.random.default_rng([0, 0]).permutation(10))
    with pytest.raises(ValueError, match="group labels"):
        batch_indices(0, 4, 10, seed=0, groups=groups)


def _fake_member(depth, log_scale):
    """A refiner stand-in returning fixed depth / log-scale maps [K+1, B, H, W]."""

    def refine(*args):
        steps, batch = depth.shape[:2]
        return {"tri_depth": np.full(depth.shape[1:], 2.0), "depth": depth, "log_scale": log_scale,
                "irm_cost": np.ones((steps - 1, batch, 2)),
                "irm_converged": np.ones((steps - 1, batch), bool),
                "log_correction": np.zeros(batch)}

    return refine


def test_ensemble_averages_depth_and_adds_the_members_disagreement_to_the_variance():
    rng = np.random.default_rng(0)
    d1, d2 = rng.uniform(0.5, 5.0, (2, 3, 2, 4, 5))
    u1, u2 = rng.normal(-1.0, 0.5, (2, 3, 2, 4, 5))
    args = (None,) * 5
    # Two identical metric members: the ensemble is the member.
    same = make_ensemble_refiner([(_fake_member(d1, u1), False)] * 2)(*args)
    np.testing.assert_allclose(same["depth"], d1, rtol=1e-6)
    np.testing.assert_allclose(same["log_scale"], u1, rtol=1e-5, atol=1e-6)
    # A metric and a relative-error member (sigma = e^u d): mixture variance, by hand.
    out = make_ensemble_refiner([(_fake_member(d1, u1), False), (_fake_member(d2, u2), True)])(*args)
    b1, b2 = np.exp(u1), np.exp(u2) * d2
    variance = (2 * b1**2 + 2 * b2**2) / 2 + ((d1 - d2) / 2) ** 2
    np.testing.assert_allclose(out["depth"], (d1 + d2) / 2, rtol=1e-6)
    np.testing.assert_allclose(np.exp(out["log_scale"]), np.sqrt(variance / 2), rtol=1e-5)
    assert np.all(np.exp(out["log_scale"]) >= np.minimum(b1, b2))
    # An underflowing scale gives a finite log-scale, not -inf.
    tiny = make_ensemble_refiner([(_fake_member(d1, u1 * 0 - 200.0), False)] * 2)(*args)
    assert np.isfinite(tiny["log_scale"]).all()
    with pytest.raises(ValueError, match="IRM steps"):
        make_ensemble_refiner([(_fake_member(d1, u1), False), (_fake_member(d1[:2], u1[:2]), False)])(*args)
    with pytest.raises(ValueError, match="at least 2"):
        make_ensemble_refiner([(_fake_member(d1, u1), False)])


def test_keep_triangulation_keeps_the_triangulated_depth_where_its_own_error_is_small():
    """Batched and unbatched outputs: the last IRM step takes the triangulated depth exactly where
    residual / (sqrt_hessian * depth) <= tau; no depth or no parallax is never kept (and gives
    no NaN); earlier steps and sigma stay; tau 0 keeps nothing."""
    rng = np.random.default_rng(0)
    tri = rng.uniform(0.5, 4.0, (2, 6, 7)).astype(np.float32)
    tri[0, 0, :3] = 0.0  # no triangulated depth
    sqrt_h = rng.uniform(0.0, 2.0, tri.shape).astype(np.float32)
    sqrt_h[1, 2, :] = 0.0  # no parallax
    residual = rng.uniform(0.0, 0.3, tri.shape).astype(np.float32)
    residual[1, 2, :] = 0.0  # 0 / 0 where both vanish
    out = {"tri_depth": tri, "residual": residual, "sqrt_hessian": sqrt_h,
           "depth": rng.uniform(0.5, 4.0, (4, *tri.shape)).astype(np.float32),
           "log_scale": rng.normal(size=(4, *tri.shape)).astype(np.float32)}
    rel = residual / np.maximum(sqrt_h * tri, 1e-30)
    expected = (tri > 0) & (sqrt_h > 0) & (rel <= 0.1)
    for batch in (slice(None), 1):  # [B, H, W] and one keyframe's [H, W]
        part = {k: v[:, batch] if k in ("depth", "log_scale") else v[batch] for k, v in out.items()}
        gated = keep_triangulation(part, 0.1)
        kept = gated["kept_triangulation"]
        np.testing.assert_array_equal(kept, expected[batch])
        assert 0 < kept.mean() < 1 and np.all(np.isfinite(gated["depth"]))
        np.testing.assert_array_equal(gated["depth"][-1],
                                      np.where(kept, part["tri_depth"], part["depth"][-1]))
        np.testing.assert_array_equal(gated["depth"][:-1], part["depth"][:-1])
        np.testing.assert_array_equal(gated["log_scale"], part["log_scale"])
        assert not keep_triangulation(part, 0.0)["kept_triangulation"].any()
    assert not expected[0, 0, :3].any() and not expected[1, 2].any()


def test_the_triangulation_error_enters_sigma_as_a_floor_in_either_unit():
    """sigma (metres) -> hypot(sigma, w residual / sqrt_hessian), the error at most the depth (and
    that cap where there is no parallax); no triangulated depth adds nothing; a relative
    log-scale stays relative to the clipped depth; every step, finite, float32."""
    rng = np.random.default_rng(1)
    tri = rng.uniform(0.5, 4.0, (2, 5, 6)).astype(np.float32)
    tri[0, 0, :2] = 0.0  # no triangulated depth
    sqrt_h = rng.uniform(0.5, 20.0, tri.shape).astype(np.float32)
    sqrt_h[1, 1, :] = 0.0  # no parallax
    residual = rng.uniform(0.0, 0.5, tri.shape).astype(np.float32)
    depth = rng.uniform(-1.0, 5.0, (3, *tri.shape)).astype(np.float32)  # the linear head can go negative
    log_scale = rng.normal(-2.0, 1.0, depth.shape).astype(np.float32)
    log_scale[0, 0, 0, 0] = -200.0  # underflows to 0
    out = {"tri_depth": tri, "residual": residual, "sqrt_hessian": sqrt_h, "depth": depth,
           "log_scale": log_scale}
    error = np.where(sqrt_h > 0, residual / np.where(sqrt_h > 0, sqrt_h, 1.0), tri)
    error = np.minimum(error, np.maximum(tri, 0.0))
    np.testing.assert_allclose(triangulation_error(tri, residual, sqrt_h), error, rtol=1e-6)
    assert np.all(error[0, 0, :2] == 0) and np.all(error[1, 1] == tri[1, 1])
    clipped = np.clip(depth, *DEPTH_RANGE)
    ranged = {**out, "depth_range": np.broadcast_to(np.float32(DEPTH_RANGE), (2, 2))}
    out = {**out, "depth": clipped}  # add_triangulation_error runs on the refiner's clipped depth
    for relative in (True, False):
        got = add_triangulation_error(out, 2.0, relative)
        assert got["log_scale"].dtype == np.float32 and np.all(np.isfinite(got["log_scale"]))
        before = sigma_metres(log_scale, clipped, relative)
        after = sigma_metres(got["log_scale"], clipped, relative)
        np.testing.assert_allclose(after[:, 0, 0, 1:], np.hypot(before, 2.0 * error)[:, 0, 0, 1:], rtol=1e-5)
        np.testing.assert_allclose(after[1:], np.hypot(before, 2.0 * error)[1:], rtol=1e-5)
        assert np.all(after >= before * (1 - 1e-6))
        np.testing.assert_array_equal(got["depth"], clipped)
    unbatched = {k: v[:, 1] if k in ("depth", "log_scale") else v[1] for k, v in out.items()}
    np.testing.assert_allclose(add_triangulation_error(unbatched, 2.0, True)["log_scale"],
                               add_triangulation_error(out, 2.0, True)["log_scale"][:, 1], rtol=1e-6)
    # The chain inside the refiner: clip, gate, the floor on the gated depth, the post-hoc scale;
    # all off: the clipped outputs, sigma unchanged.
    both = inference_outputs(ranged, post_settings(0.1, 2.0, True, 1.5))
    gated_first = add_triangulation_error(keep_triangulation(out, 0.1), 2.0, True)
    np.testing.assert_allclose(both["log_scale"], gated_first["log_scale"] + np.log(1.5), rtol=1e-6,
                               atol=1e-6)
    np.testing.assert_array_equal(both["depth"], gated_first["depth"])
    off = inference_outputs(ranged, post_settings())
    np.testing.assert_array_equal(off["log_scale"], log_scale)
    np.testing.assert_array_equal(off["depth"], clipped)
