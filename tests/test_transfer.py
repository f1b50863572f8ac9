"""The leave-one-source-out study's bookkeeping (experiments/transfer.py): config sections,
overrides, means and spreads over seeds, the table."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.transfer import SOURCES, _override  # noqa: E402
from jaxmvd.evaluation.refined import KeyframeResults, json_summary, summarize  # noqa: E402
from jaxmvd.studies.transfer import aggregate, format_table, transfer_section  # noqa: E402


def _summary(seed, noise):
    rng = np.random.default_rng(seed)
    shape = (2, 16, 16)
    gt = rng.uniform(1, 4, shape)
    tri = gt + rng.normal(0, 0.3, shape)
    sigma = rng.uniform(0.05, 0.4, shape)
    res = KeyframeResults("target", [0, 1], [[1]] * 2, np.zeros(shape + (3,)), gt, tri, np.abs(tri - gt),
                          np.ones(shape), tri, depth=(gt + rng.laplace(0, noise * sigma))[:, None],
                          sigma=sigma)
    return json_summary({"target": summarize(res)})


def test_every_source_config_names_its_targets_and_overrides_apply():
    import importlib

    for name in SOURCES:
        config = importlib.import_module(f"experiments.configs.{name}").get_config().to_dict()
        targets = transfer_section(config)["targets"]
        assert "transfer" not in config and targets
        trained = {r.split(":")[0] for r in config["data"]["train"].split(",")}
        assert not trained & {t.split(":")[0] for t in targets.split(",")}, name  # never a trained source
        assert config["data"]["calibrate"] and config["data"]["calibrate"] != config["data"]["eval"]
    with pytest.raises(ValueError, match="no transfer.targets"):
        transfer_section({"name": "default"})
    config = {"model": {"depth_scale": "none"}}
    _override(config, "model.depth_scale=median")
    _override(config, "optim.steps=20")
    assert config == {"model": {"depth_scale": "median"}, "optim": {"steps": 20}}


def test_aggregate_means_and_spreads_over_seeds_and_the_table_shows_them():
    per_seed = {s: {"same_source": {"own[150:200]": _summary(s, 1.0)["target"]},
                    "targets": _summary(10 + s, 3.0)} for s in (0, 1)}
    out = aggregate(per_seed)
    assert set(out) == {"own[150:200] (same source)", "target"}
    rmse = [per_seed[s]["targets"]["target"]["refined"]["rmse"] for s in (0, 1)]
    assert out["target"]["mean"]["refined.rmse"] == pytest.approx(np.mean(rmse))
    assert out["target"]["spread"]["refined.rmse"] == pytest.approx(np.std(rmse))
    assert out["target"]["seeds"] == [0, 1] and "sigma.coverage_90" in out["target"]["mean"]
    table = format_table({"transfer_x": out})
    assert table.count("| transfer_x | target |") == 4  # three depth rows and the sigma row
    assert " ± " in table


def test_scale_augment_bounds_are_checked():
    from experiments.configs import default
    from jaxmvd.train.settings import settings_from_dict

    c = default.get_config().to_dict()
    assert settings_from_dict(c).data.scale_augment == ()
    c["data"]["scale_augment"] = (0.5, 2.0)
    assert settings_from_dict(c).data.scale_augment == (0.5, 2.0)
    for bad in ((2.0, 0.5), (0.0, 1.0), (1.0,)):
        c["data"]["scale_augment"] = bad
        with pytest.raises(ValueError, match="scale_augment"):
            settings_from_dict(c)


def test_zoom_augment_needs_bounds_and_a_crop_whose_widest_window_fits():
    from experiments.configs import default
    from jaxmvd.train.settings import settings_from_dict

    c = default.get_config().to_dict()  # 128x160 crops of 240x320
    assert settings_from_dict(c).data.zoom_augment == ()
    c["data"]["zoom_augment"] = (0.8, 1.25)
    assert settings_from_dict(c).data.zoom_augment == (0.8, 1.25)
    for bad, why in (((1.25, 0.8), "0 < lo < hi"), ((0.5, 2.0), "fits inside"), ((1.0,), "0 < lo < hi")):
        c["data"]["zoom_augment"] = bad
        with pytest.raises(ValueError, match=why):
            settings_from_dict(c)
    c["data"]["zoom_augment"], c["data"]["train_crop"] = (0.8, 1.25), ()
    with pytest.raises(ValueError, match="needs a train_crop"):
        settings_from_dict(c)


def test_keep_triangulation_is_a_non_negative_relative_error():
    from experiments.configs import default
    from jaxmvd.train.settings import settings_from_dict

    c = default.get_config().to_dict()
    assert settings_from_dict(c).model.keep_triangulation == 0.2  # the default recipe's gate
    c["model"]["keep_triangulation"] = 0.0
    assert settings_from_dict(c).model.keep_triangulation == 0.0
    c["model"]["keep_triangulation"] = 0.2
    for bad in (-0.1, float("nan"), float("inf")):
        c["model"]["keep_triangulation"] = bad
        with pytest.raises(ValueError, match="keep_triangulation"):
            settings_from_dict(c)
    c["model"]["keep_triangulation"] = 0.2
    for bad in (-1.0, float("nan")):  # the triangulation's weight in sigma: the same check
        c["model"]["triangulation_sigma"] = bad
        with pytest.raises(ValueError, match="triangulation_sigma"):
            settings_from_dict(c)


def test_the_studied_gates_keep_the_triangulation_where_their_test_passes_and_fuse_lies_between():
    from jaxmvd.studies.gates import gate_depth, study

    rng = np.random.default_rng(3)
    shape = (2, 5, 6)
    a = {"tri_depth": rng.uniform(0.5, 4, shape), "refined": rng.uniform(0.5, 4, shape),
         "sigma": rng.uniform(0.05, 0.5, shape), "residual": rng.uniform(0, 0.3, shape),
         "sqrt_hessian": rng.uniform(0, 2, shape), "gt_depth": rng.uniform(0.5, 4, shape)}
    a["tri_depth"][0, 0] = 0.0
    a["sqrt_hessian"][1, 1] = 0.0
    depth, kept = gate_depth(a, "tri_rel", 0.2)
    tri, h = a["tri_depth"], a["sqrt_hessian"]
    with np.errstate(divide="ignore", invalid="ignore"):
        passes = (tri > 0) & (h > 0) & (a["residual"] / (h * tri) <= 0.2)
    np.testing.assert_array_equal(depth, np.where(passes, tri, a["refined"]))
    assert kept == passes[tri > 0].mean() and 0 < kept < 1
    sigma_gated, _ = gate_depth(a, "sigma", 1.0)
    near = (tri > 0) & (np.abs(a["refined"] - tri) <= a["sigma"])
    np.testing.assert_array_equal(sigma_gated, np.where(near, tri, a["refined"]))
    fused, weight = gate_depth(a, "fuse", 1.0)
    lo, hi = np.minimum(a["tri_depth"], a["refined"]), np.maximum(a["tri_depth"], a["refined"])
    assert np.all(np.isfinite(fused)) and 0 < weight < 1
    assert np.all((lo - 1e-9 <= fused) & (fused <= hi + 1e-9))
    report = study({"own": a}, {"tri_rel": (0.2,)})
    assert set(report["own"]) == {"triangulated", "refined", "tri_rel:0.2"}


def test_the_learned_gate_keeps_the_triangulation_where_its_own_error_says_it_is_right():
    """Pixels whose triangulation's own relative error is small have an exact triangulation and a
    wrong refinement, the rest the opposite: the fitted gate takes each from the right one; where
    the refinement is exact everywhere it learns to keep almost nothing."""
    from jaxmvd.studies.gates import fit_learned_gate, learned_gate_depth, learned_study

    rng = np.random.default_rng(4)
    shape = (3, 16, 16)
    gt = rng.uniform(1.0, 4.0, shape)
    sqrt_h = rng.uniform(0.5, 2.0, shape)
    precise = rng.random(shape) < 0.5
    tri_rel = np.where(precise, 0.02, 0.6)  # residual / (sqrt_h tri)
    noise = rng.choice([-1.0, 1.0], shape) * 0.3 * gt
    tri = np.where(precise, gt, gt + noise)
    refined = np.where(precise, gt + noise, gt)
    a = {"tri_depth": tri, "refined": refined, "sigma": rng.uniform(0.05, 0.5, shape),
         "residual": tri_rel * sqrt_h * tri, "sqrt_hessian": sqrt_h, "gt_depth": gt}
    a["tri_depth"][0, 0, 0] = 0.0  # no triangulation: the refined depth, no NaN
    a["sqrt_hessian"][1, 1, 1] = 0.0  # no parallax
    for loss in ("l2", "log_l1"):
        theta = fit_learned_gate(a, (0,), loss)
        depth, kept = learned_gate_depth(a, theta, (0,))
        assert np.all(np.isfinite(depth)) and depth[0, 0, 0] == refined[0, 0, 0]
        has = a["tri_depth"] > 0
        assert np.abs(depth - gt)[has].mean() < 0.02 * np.abs(noise).mean(), loss
        assert 0.4 < kept < 0.6
    b = {**a, "refined": gt.copy()}
    theta = fit_learned_gate(b, (0, 1, 2), "l2")
    assert learned_gate_depth(b, theta)[1] < 0.05
    rows, fits = learned_study({"calibrate": b, "own": a}, "calibrate")
    assert set(rows["own"]) == {f"learned@calibrate:{n}" for n in fits} and len(fits) == 4
    # Two fitting sets weigh the same whatever their sizes: a copy of the one set changes nothing.
    twice = {k: np.concatenate([v, v]) for k, v in a.items()}
    np.testing.assert_allclose(fit_learned_gate([a, twice], (0,)), fit_learned_gate(a, (0,)), atol=1e-3)
    rows, _ = learned_study({"calibrate": b, "synthetic": a}, ("calibrate", "synthetic"))
    assert all(k.startswith("learned@calibrate+synthetic:") for k in rows["synthetic"])
    with pytest.raises(ValueError, match="no pixel with GT"):
        fit_learned_gate({**a, "gt_depth": np.zeros(shape)})


def test_a_negative_or_nan_gate_is_refused_before_any_checkpoint_is_read(tmp_path):
    from jaxmvd.inference.load import load_members

    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="keep-triangulation"):
            load_members([tmp_path / "missing"], keep_triangulation=bad)


def test_the_sigma_models_are_fitted_on_the_calibration_split_and_the_fitted_weight_finds_e_tri():
    """Where the errors follow the triangulation's own error and not the network's sigma, the
    fitted weight b is large and its NLL the lowest; each model's scale a is the NLL-optimal one
    at its b; scores come for every split with the residual's and e_tri's AUSE beside them."""
    from jaxmvd.metrics.uncertainty import laplace_nll
    from jaxmvd.studies.sigma_models import fit, format_report, model_sigma, scored_pixels, study

    rng = np.random.default_rng(4)
    shape = (3, 8, 9)

    def arrays():
        tri = rng.uniform(0.5, 4.0, shape)
        sqrt_h = rng.uniform(1.0, 20.0, shape)
        residual = rng.uniform(0.0, 0.5, shape)
        e_tri = residual / sqrt_h
        gt = tri + rng.laplace(0.0, e_tri)  # errors as the triangulation says
        return {"gt_depth": gt, "tri_depth": tri, "residual": residual, "sqrt_hessian": sqrt_h,
                "sigma": rng.uniform(0.05, 0.5, shape), "refined": tri.copy()}

    collected = {"calibrate": arrays(), "target": arrays()}
    p = scored_pixels(collected["calibrate"], 0.0)
    models = {m: fit(p, m) for m in ("scale", "weight:1", "fitted")}
    assert models["scale"]["b"] == 0.0 and models["weight:1"]["b"] == 1.0 and models["fitted"]["b"] > 3.0
    nll = {m: laplace_nll(p["err"], model_sigma(p, v)) for m, v in models.items()}
    assert nll["fitted"] < nll["weight:1"] < nll["scale"]
    for m, v in models.items():  # a is optimal at its b: a 5 % change either way costs NLL
        for f in (0.95, 1.05):
            assert laplace_nll(p["err"], model_sigma(p, {**v, "a": f * v["a"]})) > nll[m]
    report = study(collected, 0.0, weights=(1.0,))
    assert set(report["models"]) == {"scale", "weight:1", "fitted"}
    assert report["target"]["fitted"]["ause"] < report["target"]["scale"]["ause"]
    assert "residual_ause" in report["target"] and "| target | fitted |" in format_report(report)
