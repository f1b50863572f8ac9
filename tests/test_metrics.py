"""Metrics on hand-computed cases."""

import numpy as np
import pytest
from conftest import jit_init

from jaxmvd.metrics import depth_metrics, sparsification, uncertainty_table


def test_depth_metrics_hand_computed():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])
    pred = np.array([[1.0, 2.5], [3.0, 9.0]])  # last pixel has no GT
    m = depth_metrics(pred, gt)
    # Errors on the 3 valid pixels: 0, 0.5, 1.0
    assert m["mad"] == pytest.approx(0.5)
    assert m["rmse"] == pytest.approx(np.sqrt((0 + 0.25 + 1.0) / 3))
    assert m["abs_rel"] == pytest.approx((0 + 0.25 + 0.25) / 3)
    assert m["sq_rel"] == pytest.approx((0 + 0.125 + 0.25) / 3)
    g = np.log([1.0, 2.0, 4.0]) - np.log([1.0, 2.5, 3.0])
    assert m["log_rmse"] == pytest.approx(np.sqrt(np.mean(g**2)))
    assert m["sc_inv"] == pytest.approx(np.sqrt(np.mean(g**2) - np.mean(g) ** 2))
    inv = 1 / np.array([1.0, 2.0, 4.0]) - 1 / (np.array([1.0, 2.5, 3.0]) + 1e-4)
    assert m["irmse"] == pytest.approx(np.sqrt(np.mean(inv**2)))
    # ratios 1, 1.25, 1.333: strict < thresholds
    assert m["delta_1.05"] == pytest.approx(100 / 3)
    assert m["delta_1.25"] == pytest.approx(100 / 3)  # 1.25 is not < 1.25
    assert m["delta_1.25^2"] == pytest.approx(100.0)


def test_image_vs_pixel_averaging():
    gt = np.ones((2, 1, 4))
    pred = gt.copy()
    pred[0, 0, 0] = 2.0  # one wrong pixel in image 0
    gt[1, 0, 1:] = 0.0  # image 1 has a single valid pixel
    img = depth_metrics(pred, gt, average="image")
    pix = depth_metrics(pred, gt, average="pixel")
    assert img["mad"] == pytest.approx((0.25 + 0.0) / 2)
    assert pix["mad"] == pytest.approx(1.0 / 5)


def test_empty_images_are_skipped_and_empty_mask_raises():
    gt = np.stack([np.ones((2, 2)), np.zeros((2, 2))])
    assert depth_metrics(gt * 1.5, gt)["mad"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="no pixel"):
        depth_metrics(gt, np.zeros_like(gt))


def test_uncertainty_table():
    gt = np.full((1, 1, 4), 2.0)
    pred = np.array([[[2.0, 2.0, 3.0, 4.0]]])
    sigma = np.array([[[0.1, 0.2, 0.5, 1.0]]])
    rows = uncertainty_table(pred, gt, sigma, thresholds=[0.15, 0.6, 2.0, 0.01])
    assert [r["valid_percent"] for r in rows] == [25.0, 75.0, 100.0, 0.0]
    assert rows[0]["rmse"] == 0.0
    assert rows[1]["mad"] == pytest.approx(1 / 3)
    assert np.isnan(rows[3]["rmse"])


def test_sparsification_oracle_and_ause():
    gt = np.full(100, 2.0)
    err = np.linspace(0, 1, 100)
    pred = gt + err
    perfect = sparsification(pred, gt, sigma=err, fractions=[0.0, 0.5])
    assert perfect["ause"] == pytest.approx(0.0)
    np.testing.assert_allclose(perfect["curve"], perfect["oracle"])
    assert perfect["curve"][0] == pytest.approx(1.0)
    assert perfect["curve"][1] == pytest.approx(np.sqrt(np.mean(err[:50] ** 2)) / np.sqrt(np.mean(err**2)))
    reverse = sparsification(pred, gt, sigma=-err, fractions=[0.0, 0.5])
    # removing the best half: curve rises above 1 while the oracle falls
    assert reverse["curve"][1] > 1.0 > reverse["oracle"][1]
    assert reverse["ause"] == pytest.approx(0.5 * (reverse["curve"][1] - reverse["oracle"][1]) / 2 + 0.0)


def test_uncertainty_diagnostic_shares():
    """jaxmvd.studies.uncertainty: the oracle earns 100 % of its own gain, a ranking by
    the error's keyframe alone earns the keyframe oracle's share, and a reversed ranking loses."""
    from jaxmvd.studies.uncertainty import gain_share, rankings

    rng = np.random.default_rng(0)
    n = 4000
    keyframe = np.repeat(np.arange(4), n // 4)
    gt = rng.uniform(1, 3, n)
    err = rng.exponential(0.1, n) * (1 + keyframe)  # keyframe 3 is the worst
    pooled = {"gt": gt, "depth": gt + err, "depth_flip": gt + err, "sigma": err, "sigma_flip": err,
              "depth_0": gt + err, "keyframe": keyframe}
    shares, oracle = rankings(pooled)
    assert 0 < oracle < 1
    np.testing.assert_allclose(shares["predicted sigma"], 1.0)
    assert 0 < shares["keyframe oracle (keyframe RMSE)"] < 1
    np.testing.assert_allclose(shares["keyframe oracle x sigma / keyframe median sigma"], 1.0, atol=0.05)
    assert gain_share(err, -err) < 0


@pytest.mark.parametrize("depth_scale", ["none", "median"])
def test_uncertainty_head_refit_moves_only_the_head_and_lowers_its_loss(depth_scale):
    """jaxmvd.studies.uncertainty (diagnose_uncertainty.py --refit-head): the captured head input and shift
    reproduce the DRN's own log-scale; re-fitting changes only the uncertainty head's weights
    and lowers the Laplace loss of its examples; zero steps change nothing."""
    import jax

    from jaxmvd.models import DRN
    from jaxmvd.studies.uncertainty import head_examples, refit_uncertainty_head

    rng = np.random.default_rng(0)
    model = DRN(irm="surrogate", iterations=2, config="tiny", depth_scale=depth_scale)
    depth = rng.uniform(1, 3, (1, 64, 64, 1)).astype(np.float32)
    x = {"image": rng.uniform(size=(1, 64, 64, 3)).astype(np.float32),
         "normals": rng.normal(size=(1, 64, 64, 3)).astype(np.float32), "tri_depth": depth,
         "confidence": np.abs(rng.normal(size=(1, 64, 64, 2))).astype(np.float32),
         "gt_depth": (depth[..., 0] * rng.uniform(0.7, 1.3, (1, 64, 64))).astype(np.float32)}
    variables = jit_init(model, jax.random.key(0), x["image"], x["normals"], x["tri_depth"], x["confidence"])
    apply = jax.jit(model.apply)
    out = apply(variables, x["image"], x["normals"], x["tri_depth"], x["confidence"])
    example = jax.tree.map(np.asarray, jax.jit(lambda v: head_examples(model, v, x))(variables))
    np.testing.assert_allclose(example["depth"], out["depth"], rtol=1e-5, atol=1e-6)  # two compilations

    same, _ = refit_uncertainty_head(model, variables, [example], 0, "absolute")
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(variables)))
    refitted, losses = refit_uncertainty_head(model, variables, [example], 40, "absolute", learning_rate=1e-2)
    assert np.mean(losses[-5:]) < losses[0] - 0.05
    for name, leaf in variables["params"].items():
        moved = not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(leaf),
                                                             jax.tree.leaves(refitted["params"][name])))
        assert moved == (name == "depth_output_uncertainty"), name
    new_out = apply(refitted, x["image"], x["normals"], x["tri_depth"], x["confidence"])
    np.testing.assert_array_equal(new_out["depth"], out["depth"])
    assert not np.allclose(new_out["log_scale"], out["log_scale"])


# --- calibration of sigma ----------------------------------------------------------------------

def test_laplace_coverage_nll_and_the_fitted_scale():
    from jaxmvd.metrics import fit_sigma_scale, laplace_coverage, laplace_nll, reliability

    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.05, 0.5, 200_000)
    err = rng.laplace(0.0, sigma)  # errors that really are Laplace(0, sigma)
    cover = laplace_coverage(err, sigma)
    assert cover.keys() == {"50", "80", "90"}
    for p, c in cover.items():
        assert abs(c - float(p)) < 0.5
    r = reliability(err, sigma)
    assert len(r["expected"]) == 19 and np.allclose(r["observed"], r["expected"], atol=0.6)
    # sigma reported 3x too small: the fitted factor restores it, and its NLL is the least.
    s = fit_sigma_scale(err, sigma / 3)
    assert s == pytest.approx(3.0, rel=0.01)
    nll = laplace_nll(err, s * sigma / 3)
    assert nll < laplace_nll(err, 0.9 * s * sigma / 3) and nll < laplace_nll(err, 1.1 * s * sigma / 3)
    assert laplace_coverage(err, sigma / 3)["90"] < 60
    # Guard: a zero sigma (underflowed e^u) gives a finite NLL.
    assert np.isfinite(laplace_nll([0.1, 0.0], [0.0, 0.0]))
    with pytest.raises(ValueError, match="equal, non-empty"):
        laplace_coverage([], [])


def _results(scale=1.0, seed=0):
    from jaxmvd.evaluation.refined import KeyframeResults

    rng = np.random.default_rng(seed)
    shape = (3, 16, 16)
    gt = rng.uniform(1, 4, shape)
    tri = np.where(rng.uniform(size=shape) < 0.2, 0.0, gt + rng.normal(0, 0.2, shape))
    sigma = rng.uniform(0.05, 0.4, shape)
    refined = gt + rng.laplace(0, 2 * sigma)  # sigma half the true scale
    return KeyframeResults("seq", [0, 1, 2], [[1]] * 3, np.zeros(shape + (3,)), gt, tri, np.abs(tri - gt),
                           np.ones(shape), tri, depth=refined[:, None], sigma=scale * sigma,
                           sigma_scale=scale)


def test_the_sigma_scale_changes_what_sigma_means_not_its_ranking():
    from jaxmvd.evaluation.refined import fit_calibration, format_tables, json_summary, summarize

    fit = fit_calibration([_results()])
    assert fit["sigma_scale"] == pytest.approx(2.0, rel=0.1) and fit["nll"] < fit["nll_raw"]
    assert fit["pixels"] == int(((_results().gt_depth > 0) & (_results().tri_depth > 0)).sum())
    raw, scaled = summarize(_results()), summarize(_results(fit["sigma_scale"]))
    for key in ("ause", "rmse_kept"):
        assert scaled["uncertainty"][key] == raw["uncertainty"][key]
    c, r = scaled["uncertainty"]["calibration"], raw["uncertainty"]["calibration"]
    assert c["raw"]["coverage"] == pytest.approx(r["coverage"]) and c["sigma_scale"] == fit["sigma_scale"]
    assert abs(c["coverage"]["90"] - 90) < abs(r["coverage"]["90"] - 90)
    schema = json_summary({"seq": scaled})["seq"]["uncertainty"]["calibration"]
    assert schema["coverage"].keys() == {"50", "80", "90"} and {"nll", "sigma_scale"} <= schema.keys()
    assert "Calibration" in format_tables({"seq": scaled}, (16, 16), {"window": 3, "weighting": "none"})
    with pytest.raises(ValueError, match="unscaled"):
        fit_calibration([_results(2.0)])


def test_a_calibration_is_read_only_for_the_step_it_was_fitted_for(tmp_path):
    from jaxmvd.checkpoint import read_calibration, write_calibration

    assert read_calibration(tmp_path, 8) is None
    write_calibration(tmp_path, 8, {"sigma_scale": 1.7})
    assert read_calibration(tmp_path, 8)["sigma_scale"] == 1.7
    with pytest.warns(UserWarning, match="fitted for step 8, not the loaded step 10"):
        assert read_calibration(tmp_path, 10) is None
