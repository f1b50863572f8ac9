"""Self-supervised adaptation (`jaxmvd adapt`): its losses, that it never reads depth, that it
moves refined depth toward ground truth it never saw, resumption, and degenerate sequences.
Tiny sizes; the source checkpoint is the shared smoke run (64x96)."""

import json
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmvd.checkpoint import Checkpointer
from jaxmvd.data import SyntheticSequence, build_sample, open_sequence
from jaxmvd.geometry import select_frames
from jaxmvd.losses import reprojection_loss, smoothness_loss
from jaxmvd.losses.self_supervised import reprojection_error
from jaxmvd.train.adapt import AdaptSettings, adapt_checkpoint

SIZE = (64, 96)
TINY = dict(batch_size=2, crop=(32, 48), checkpoint_every=2, progress=False)


def _planned(seq, keyframes, offsets=(-2, -1, 1, 2)):
    return {k: select_frames(seq.cam_to_world, k, "fixed", offsets, 4) for k in keyframes}


def _params(workdir):
    ckpt = Checkpointer(workdir / "checkpoints")
    variables, _ = ckpt.restore_variables()
    ckpt.close()
    return jax.tree.leaves(variables)


@pytest.fixture(scope="module")
def synthetic():
    return SyntheticSequence(num_frames=16, size=SIZE, seed=3)


@pytest.fixture(scope="module")
def sample(synthetic):
    return build_sample(synthetic, 6, [4, 8], SIZE)


def test_the_reprojection_error_is_least_at_the_true_depth_and_crops_agree(sample):
    images = jnp.asarray(sample["images"] / 255.0, jnp.float32)
    K, poses, gt = (jnp.asarray(sample[k]) for k in ("K", "rel_poses", "gt_depth"))
    errors = {}
    for s in (0.8, 0.9, 1.0, 1.1, 1.25):
        error, used = reprojection_error(gt * s, images[0], images[1:], K, poses, jnp.array([0, 0]))
        errors[s] = float(error.sum() / used.sum())
    assert min(errors, key=errors.get) == 1.0, errors
    # A crop sees the same error at its pixels as the whole keyframe (the views stay whole).
    full, _ = reprojection_error(gt, images[0], images[1:], K, poses, jnp.array([0, 0]))
    crop, _ = reprojection_error(gt[8:40, 16:64], images[0, 8:40, 16:64], images[1:], K, poses,
                                 jnp.array([8, 16]))
    np.testing.assert_allclose(crop[1:-1, 1:-1], full[9:39, 17:63], atol=1e-6)


def test_a_static_view_is_masked_out_and_every_gradient_stays_finite(sample):
    images = jnp.asarray(sample["images"] / 255.0, jnp.float32)
    K = jnp.asarray(sample["K"])
    static = jnp.broadcast_to(jnp.eye(4), (2, 4, 4))  # no motion: the auto-mask's case
    # and a depth with points that land behind the views (a view 10 m ahead)
    ahead = jnp.asarray(sample["rel_poses"]).at[:, 2, 3].set(-10.0)
    for poses, views in ((static, jnp.stack([images[0], images[0]])), (ahead, images[1:])):
        def loss(d, poses=poses, views=views):
            photo, _ = reprojection_loss(d[None], images[0][None], views[None], K[None], poses[None],
                                         jnp.zeros((1, 2), jnp.int32))
            return photo + smoothness_loss(d[None], images[0][None])

        value, grad = jax.value_and_grad(loss)(jnp.asarray(sample["gt_depth"]))
        assert np.isfinite(float(value)) and bool(jnp.all(jnp.isfinite(grad)))
    _, used = reprojection_error(jnp.asarray(sample["gt_depth"]), images[0], jnp.stack([images[0]] * 2), K,
                                 static, jnp.array([0, 0]))
    assert not bool(used.any())  # a view that matches without moving says nothing about depth


def test_adapt_never_reads_depth(smoke_run, synthetic, tmp_path, monkeypatch):
    workdir, _ = smoke_run
    folder = synthetic.write_dvmvs(tmp_path / "seq")
    settings = AdaptSettings(steps=2, calibrate_every=3, self_label=1.0, smoothness=1e-3, **TINY)  # all three
    keyframes = [3, 6, 9, 12]
    runs = {}
    seq = open_sequence(folder)
    runs["with depth"] = adapt_checkpoint(seq, _planned(seq, keyframes), workdir, tmp_path / "a", settings,
                                          log=lambda *_: None)

    import jaxmvd.data.sequence as sequence

    def refuse(*args, **kwargs):
        raise AssertionError("adapt read a depth map")

    monkeypatch.setattr(sequence, "read_depth", refuse)
    runs["reader raises"] = adapt_checkpoint(seq, _planned(seq, keyframes), workdir, tmp_path / "b", settings,
                                             log=lambda *_: None)
    monkeypatch.undo()
    import shutil

    shutil.rmtree(folder / "depth")
    seq = open_sequence(folder)
    assert not seq.has_depth
    runs["no depth files"] = adapt_checkpoint(seq, _planned(seq, keyframes), workdir, tmp_path / "c",
                                              settings, log=lambda *_: None)
    reference = _params(tmp_path / "a")
    for name in ("b", "c"):
        for x, y in zip(reference, _params(tmp_path / name)):
            np.testing.assert_array_equal(x, y)
    scales = {k: r["calibration"]["sigma_scale"] for k, r in runs.items()}
    assert len(set(scales.values())) == 1, scales


def _refined_rmse(workdir, seq, planned):
    """RMSE of refined depth (gate off, so that the network's own depth is scored) on GT."""
    from jaxmvd.inference.load import load_members
    from jaxmvd.pipeline import compute_flows

    (member,) = load_members([workdir], keep_triangulation=0.0)
    refine = member.refiner()
    errors = []
    for k, views in planned.items():
        s = build_sample(seq, k, views, SIZE)
        flows, valid = compute_flows(s, "dis")
        out = refine(s["images"][None], flows[None], valid[None], s["K"][None], s["rel_poses"][None])
        gt = s["gt_depth"]
        mask = (gt > 0) & (out["tri_depth"][0] > 0)
        errors.append((out["depth"][-1, 0] - gt)[mask])
    return float(np.sqrt(np.mean(np.square(np.concatenate(errors)))))


@pytest.mark.slow
def test_adapt_lowers_its_loss_and_moves_refined_depth_toward_gt_it_never_read(smoke_run, tmp_path):
    workdir, _ = smoke_run
    seq = SyntheticSequence(num_frames=24, size=SIZE, seed=11)
    planned = _planned(seq, range(2, 22, 2))
    before = _refined_rmse(workdir, seq, planned)
    summary = adapt_checkpoint(seq, planned, workdir, tmp_path / "adapted",
                               AdaptSettings(steps=40, learning_rate=1e-3, calibrate_every=0, **TINY),
                               log=lambda *_: None)
    after = _refined_rmse(tmp_path / "adapted", seq, planned)
    records = [json.loads(line) for line in (tmp_path / "adapted" / "metrics.jsonl").read_text().splitlines()]
    first, last = (np.mean([r["loss"] for r in records[i:i + 5]]) for i in (0, len(records) - 5))
    assert last < first, (first, last)
    assert after < 0.9 * before, (before, after)
    assert summary["calibration"]["fitted_on"].startswith("the source run")  # calibrate_every 0


def test_a_sequence_without_parallax_or_confident_pixels_says_why(smoke_run, tmp_path):
    workdir, _ = smoke_run
    static = SyntheticSequence(num_frames=8, size=SIZE, seed=1)
    static.cam_to_world[:] = static.cam_to_world[0]
    with pytest.raises(ValueError, match="no keyframe has 1 % of its pixels triangulated.*parallax"):
        adapt_checkpoint(static, _planned(static, [3, 4], (-1, 1)), workdir, tmp_path / "static",
                         AdaptSettings(steps=1, **TINY), log=lambda *_: None)
    seq = SyntheticSequence(num_frames=8, size=SIZE, seed=1)
    with pytest.raises(ValueError, match="no triangulated pixel passes the self-label test.*--self-label 0"):
        adapt_checkpoint(seq, _planned(seq, [3, 4], (-1, 1)), workdir, tmp_path / "tau",
                         AdaptSettings(steps=1, tau=1e-12, self_label=1.0, **TINY), log=lambda *_: None)


def test_another_sequence_into_the_same_workdir_is_refused(smoke_run, synthetic, tmp_path):
    workdir, _ = smoke_run
    settings = AdaptSettings(steps=0, **TINY)
    adapt_checkpoint(synthetic, _planned(synthetic, [3, 6, 9]), workdir, tmp_path / "w", settings,
                     log=lambda *_: None)
    other = SyntheticSequence(num_frames=16, size=SIZE, seed=4)
    with pytest.raises(ValueError, match="holds an adaptation of other inputs.*poses"):
        adapt_checkpoint(other, _planned(other, [3, 6, 9]), workdir, tmp_path / "w", settings,
                         log=lambda *_: None)


KILLED = textwrap.dedent("""
    import sys
    from pathlib import Path
    from jaxmvd.data import SyntheticSequence
    from jaxmvd.geometry import select_frames
    from jaxmvd.train.adapt import AdaptSettings, adapt_checkpoint
    seq = SyntheticSequence(num_frames=16, size=(64, 96), seed=3)
    planned = {k: select_frames(seq.cam_to_world, k, "fixed", (-2, -1, 1, 2), 4) for k in (3, 6, 9, 12)}
    adapt_checkpoint(seq, planned, Path(sys.argv[1]), Path(sys.argv[2]),
                     AdaptSettings(steps=6, batch_size=2, crop=(32, 48), checkpoint_every=2, progress=False,
                                   kill_at_step=3))
""")


@pytest.mark.slow
def test_an_interrupted_adaptation_resumes_to_the_uninterrupted_parameters(smoke_run, synthetic, tmp_path):
    workdir, _ = smoke_run
    planned = _planned(synthetic, (3, 6, 9, 12))
    settings = AdaptSettings(steps=6, **TINY)
    adapt_checkpoint(synthetic, planned, workdir, tmp_path / "whole", settings, log=lambda *_: None)
    killed = subprocess.run([sys.executable, "-c", KILLED, str(workdir), str(tmp_path / "resumed")],
                            capture_output=True, text=True)
    assert killed.returncode == 3, killed.stderr[-2000:]
    assert Checkpointer(tmp_path / "resumed" / "checkpoints").latest_step() == 2
    summary = adapt_checkpoint(synthetic, planned, workdir, tmp_path / "resumed", settings,
                               log=lambda *_: None)
    for x, y in zip(_params(tmp_path / "whole"), _params(tmp_path / "resumed")):
        np.testing.assert_array_equal(x, y)
    steps = [json.loads(line)["step"] for line in
             (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 7)) and summary["steps"] == 6


@pytest.mark.slow
def test_predict_with_adapt_is_one_command(smoke_run, tmp_path, capsys):
    from jaxmvd.cli import main

    workdir, _ = smoke_run
    out = tmp_path / "out"
    assert main(["predict", "embedded", "--checkpoint", str(workdir), "--out", str(out), "--keyframes",
                 "40:60:5", "--adapt", "2", "--crop", "32", "48", "--batch-size", "2", "--no-progress",
                 "--no-panels", "--no-check"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == ["00043", "00048", "00053", "00058"]  # names: file numbers
    meta = Checkpointer(out / "adapted" / "checkpoints").restore_meta()
    assert meta["adapted"]["sequence"].endswith("hololens_dvmvs")
    assert meta["adapted"]["settings"]["steps"] == 2
    settings = json.loads((out / "settings.json").read_text())
    assert settings["extra"]["checkpoint"] == str(out / "adapted")


def test_settings_without_a_loss_that_sees_the_images_are_refused():
    from jaxmvd.train.adapt import AdaptSettings

    with pytest.raises(ValueError, match="smoothness loss alone flattens"):
        AdaptSettings(photometric=0.0, smoothness=1e-3)
    with pytest.raises(ValueError, match="one of them > 0"):
        AdaptSettings(photometric=0.0)
    AdaptSettings(photometric=0.0, self_label=1.0, smoothness=1e-3)  # anchored by the self-labels
