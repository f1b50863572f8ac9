"""Metric scale is a unit: the scale-free pipeline (a DRN with depth_scale="median") gives s times
the depth and sigma of a sequence whose depth and camera translations are multiplied by s."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_init

from jaxmvd.data import EMBEDDED_SAMPLE, build_sample, open_sequence
from jaxmvd.geometry import keyframe_scale, triangulate, triangulate_relative
from jaxmvd.models import DRN, RAFT
from jaxmvd.models.irm import VARIANTS
from jaxmvd.pipeline import (
    DEPTH_RANGE,
    RELATIVE_DEPTH_RANGE,
    RaftFlow,
    compute_flows,
    make_keyframe_predictor,
    make_refiner,
    post_settings,
)

SCALES = (0.1, 0.3, 3.0, 10.0)
SIZE = (64, 80)  # the DRN needs multiples of 16, RAFT of 8
KEYFRAME, VIEWS = 60, [58, 59, 61, 62]
# Every inference-only step on: the gate, the triangulation's error in sigma, a post-hoc scale.
POST = post_settings(keep_triangulation=0.2, triangulation_sigma=1.0, sigma_relative=True, sigma_scale=1.3)


@pytest.fixture(scope="module")
def embedded():
    return open_sequence(EMBEDDED_SAMPLE)


@pytest.fixture(scope="module")
def samples(embedded):
    """{s: the keyframe's sample in the world scaled by s}, and its DIS flows (images, hence flows,
    do not change with s)."""
    out = {s: build_sample(embedded.rescaled(s), KEYFRAME, VIEWS, SIZE) for s in (1.0, *SCALES)}
    return out, compute_flows(out[1.0], "dis")


def _sigma(out):
    """The Laplace scale in metres of a relative-error model's outputs, every IRM step."""
    return np.exp(out["log_scale"]) * out["depth"]


def test_a_rescaled_sequence_scales_depth_and_translations_and_nothing_else(embedded):
    scaled = embedded.rescaled(0.3)
    a, b = embedded[KEYFRAME], scaled[KEYFRAME]
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.K, b.K)
    np.testing.assert_allclose(b.depth, 0.3 * a.depth, rtol=1e-6)
    np.testing.assert_allclose(b.cam_to_world[:3, 3], 0.3 * a.cam_to_world[:3, 3], rtol=1e-12)
    np.testing.assert_array_equal(b.cam_to_world[:3, :3], a.cam_to_world[:3, :3])
    np.testing.assert_allclose(scaled.cam_to_world[:, :3, 3], 0.3 * embedded.cam_to_world[:, :3, 3])
    assert len(scaled) == len(embedded) and scaled.names == embedded.names
    np.testing.assert_allclose(scaled.rescaled(10.0)[KEYFRAME].depth, 3.0 * a.depth, rtol=1e-6)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="world scale"):
            embedded.rescaled(bad)


def test_the_relative_depth_gate_is_scale_free_and_the_metric_one_is_not(samples):
    """On real DIS flows: depth and residual times s, sqrt Hessian and the triangulated pixels
    unchanged at every s under the relative gate; under the reference's metric (0.1, 10) m gate a
    world shrunk 10x loses the views whose depth fell below 0.1 m, and the fused depth changes."""
    by_scale, (flows, valid) = samples

    def tri(s, relative):
        x = by_scale[s]
        args = (jnp.asarray(flows), x["K"], x["rel_poses"])
        if relative:
            return triangulate_relative(*args, RELATIVE_DEPTH_RANGE, jnp.asarray(valid))
        return triangulate(*args, DEPTH_RANGE, jnp.asarray(valid)), None

    base, scale = tri(1.0, True)
    assert 0.5 < float(scale) < 10.0 and float(np.mean(base.depth > 0)) > 0.5
    for s in SCALES:
        t, sc = tri(s, True)
        np.testing.assert_allclose(float(sc), s * float(scale), rtol=1e-5)
        np.testing.assert_array_equal(t.depth > 0, base.depth > 0)
        np.testing.assert_allclose(t.depth, s * base.depth, rtol=1e-4)
        np.testing.assert_allclose(t.residual, s * base.residual, rtol=1e-4, atol=1e-6 * s)
        np.testing.assert_allclose(t.sqrt_hessian, base.sqrt_hessian, rtol=1e-4)
    metric_base, _ = tri(1.0, False)
    metric_small, _ = tri(0.1, False)
    changed = np.abs(metric_small.depth - 0.1 * metric_base.depth) > 0.01 * 0.1 * metric_base.depth
    assert np.mean(changed) > 0.05  # 7.7 %: the pixels nearer than 1 m


def test_keyframe_scale_has_no_nan_without_parallax():
    """Identical views (zero parallax): no single-view depth, the scale falls back to 1, finite."""
    flows = jnp.zeros((2, 8, 8, 2))
    poses = jnp.tile(jnp.eye(4), (2, 1, 1))
    K = jnp.asarray([[20.0, 0, 4], [0, 20.0, 4], [0, 0, 1]])
    assert float(keyframe_scale(flows, K, poses)) == 1.0
    tri, scale = triangulate_relative(flows, K, poses, RELATIVE_DEPTH_RANGE)
    assert float(scale) == 1.0 and not np.any(np.asarray(tri.depth))


def _tiny_drn(irm, depth_scale="median"):
    model = DRN(irm=irm, iterations=2, config="tiny", depth_scale=depth_scale, relative_log_scale=True)
    z = jnp.zeros((1, *SIZE, 3))
    variables = jit_init(model, jax.random.key(3), z, z, jnp.ones((1, *SIZE, 1)), jnp.zeros((1, *SIZE, 2)))
    return model, variables


def _assert_equivariant(outs, rtol=1e-4, gated=True):
    base = outs[1.0]
    if gated:  # the gate is exercised, not vacuous (DIS flow; a random RAFT's flows keep nothing)
        assert 0 < base["kept_triangulation"].mean() < 1
    for s in SCALES:
        out = outs[s]
        np.testing.assert_allclose(out["depth"], s * base["depth"], rtol=rtol)  # every IRM step
        np.testing.assert_allclose(_sigma(out), s * _sigma(base), rtol=rtol)
        np.testing.assert_allclose(out["tri_depth"], s * base["tri_depth"], rtol=rtol)
        np.testing.assert_allclose(out["depth_range"], s * base["depth_range"], rtol=rtol)
        np.testing.assert_array_equal(out["kept_triangulation"], base["kept_triangulation"])


@pytest.mark.parametrize("irm", VARIANTS)
def test_the_refiner_is_scale_equivariant_for_every_irm_variant(samples, irm):
    by_scale, (flows, valid) = samples
    model, variables = _tiny_drn(irm)
    refine = make_refiner(model, variables, post=POST)
    outs = {s: refine(x["images"][None], flows[None], valid[None], x["K"][None], x["rel_poses"][None])
            for s, x in by_scale.items()}
    _assert_equivariant(outs)


def test_the_reference_architecture_is_not_scale_equivariant(samples):
    """The authors' metric-input DRN (depth_scale="none") stays as it is: its depth at s = 0.3
    is not 0.3 times its depth at s = 1 (so the test above can fail)."""
    by_scale, (flows, valid) = samples
    model, variables = _tiny_drn("surrogate", depth_scale="none")
    refine = make_refiner(model, variables)
    a, b = (refine(by_scale[s]["images"][None], flows[None], valid[None], by_scale[s]["K"][None],
                   by_scale[s]["rel_poses"][None]) for s in (1.0, 0.3))
    assert np.max(np.abs(b["depth"][-1] - 0.3 * a["depth"][-1]) / (0.3 * np.abs(a["depth"][-1]))) > 1e-2


@pytest.mark.slow
@pytest.mark.parametrize("irm", ["surrogate", "solver"])
def test_the_keyframe_predictor_is_scale_equivariant(samples, irm):
    """The one jitted program from images and poses (RAFT inside) to depth and sigma. It runs the
    refiner's own traced function (tested above for every IRM variant) on RAFT's flows, which see
    the images only; two variants here (the reference's and the optimistix solver) keep the slow
    tier's time, each program compiling for ~20 s."""
    by_scale, _ = samples
    z = jnp.zeros((1, *SIZE, 3))
    raft_model = RAFT("small")
    raft = RaftFlow(raft_model, jit_init(raft_model, jax.random.key(0), z, z, iters=1), iters=1)
    model, variables = _tiny_drn(irm)
    predict = make_keyframe_predictor(model, variables, raft, post=POST)
    _assert_equivariant({s: predict(x["images"], x["K"], x["rel_poses"]) for s, x in by_scale.items()},
                        gated=False)


def test_pictures_colour_depth_over_the_scene_s_own_range(embedded):
    """Panels and predict's sigma PNG colour over the scene's range: the same keyframe at s = 0.15
    (a tabletop) gets s times the colour range, not one dark colour of a fixed 0-5 m map; GT first,
    else the next map with valid pixels; nothing valid: the reference's 0-5 m."""
    from jaxmvd.evaluation.report import ERROR_SHARE, colour_ranges

    depth = embedded[KEYFRAME].depth
    lo, hi, err = colour_ranges(depth)
    assert 0 < lo < hi < 10 and err == pytest.approx(ERROR_SHARE * hi)
    np.testing.assert_allclose(colour_ranges(0.15 * depth), (0.15 * lo, 0.15 * hi, 0.15 * err), rtol=1e-5)
    np.testing.assert_allclose(colour_ranges(np.zeros_like(depth), 0.15 * depth), colour_ranges(0.15 * depth))
    assert colour_ranges(None, np.zeros((4, 4))) == (0.0, 5.0, ERROR_SHARE * 5.0)


def test_the_scale_study_checks_its_targets_and_merges_seeds():
    """jaxmvd.studies.scale on hand-made rows: ratios and gains against the checkpoint's own
    triangulation, flatness of abs_rel over s, and two studies' seeds averaged into one label."""
    from jaxmvd.studies.scale import check_targets, mean_rows, merge_sweeps

    def rows(refined_abs_rel, refined_rmse=0.4):
        tri = {"abs_rel": 0.2, "rmse_over_s": 0.5, "delta_1.05": 30.0, "delta_1.25": 70.0, "coverage": 99.0}
        ref = {"abs_rel": refined_abs_rel, "rmse_over_s": refined_rmse, "delta_1.05": 29.0,
               "delta_1.25": 75.0, "coverage": 99.0, "sigma_90": 90.0}
        return {"triangulated": tri, "refined": ref}

    def sweep(label, values):
        return {"seq": {label: {str(s): {"seeds": [rows(v)], **mean_rows([rows(v)])}
                                for s, v in zip((0.5, 1.0, 2.0), values)}}}

    flat = check_targets(sweep("a", (0.16, 0.16, 0.1601)), "a")["seq"]
    assert flat["flat"] and flat["all_met"]
    assert flat["per_scale"]["1.0"]["values"]["rmse_ratio"] == pytest.approx(0.8)
    assert flat["per_scale"]["1.0"]["values"]["delta_1.05_gain"] == pytest.approx(-1.0)
    drifting = check_targets(sweep("a", (0.16, 0.17, 0.19)), "a")["seq"]
    assert not drifting["flat"] and not drifting["all_met"]
    assert not drifting["per_scale"]["2.0"]["met"]["abs_rel_ratio"]  # 0.19 / 0.2 > 0.9: missed

    merged = merge_sweeps([sweep("s0", (0.16,) * 3), sweep("s1", (0.18,) * 3)], {"both": ["s0", "s1"]})
    assert merged["seq"]["both"]["1.0"]["refined"]["abs_rel"] == pytest.approx(0.17)
    assert merged["seq"]["both"]["1.0"]["refined_spread"]["abs_rel"] == pytest.approx(0.01)
    assert len(merged["seq"]["both"]["1.0"]["seeds"]) == 2


def test_check_reports_baseline_to_depth_ratios_and_warns_on_too_little_parallax():
    """`jaxmvd check`: every checked keyframe's views as baseline / scene depth; a camera that
    barely moves is named in a warning (not a problem: the poses are right), and a wider
    trajectory is not."""
    from jaxmvd.data import SyntheticSequence
    from jaxmvd.inference.checks import MIN_BASELINE_RATIO, check_sequence

    creeping = check_sequence(SyntheticSequence(num_frames=12, size=(48, 64), step=0.002), num_pairs=2,
                              size=(48, 64))
    ratios = [r for _, _, rs in creeping.parallax.values() for r in rs]
    assert creeping.parallax and max(ratios) < MIN_BASELINE_RATIO
    assert len(creeping.warnings) == 1 and "parallax" in creeping.warnings[0]
    assert all(str(k) in creeping.warnings[0] for k in creeping.parallax)
    assert "baseline / scene depth" in creeping.format()
    moving = check_sequence(SyntheticSequence(num_frames=12, size=(48, 64), step=0.08), num_pairs=2,
                            size=(48, 64))
    assert not moving.warnings and min(max(rs) for _, _, rs in moving.parallax.values()) > MIN_BASELINE_RATIO
