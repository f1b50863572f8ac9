"""The `jaxmvd` command on the embedded sample: predict's files, the fused point cloud, resuming,
the pose check on real poses, whole-keyframe inference and checkpoint conversion."""

import dataclasses
import functools
import json
import subprocess
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_init
from plyfile import PlyData

from jaxmvd.cli import main
from jaxmvd.data import EMBEDDED_SAMPLE, build_sample, open_sequence
from jaxmvd.inference.checks import check_sequence
from jaxmvd.inference.outputs import read_depth_png
from jaxmvd.models import DRN, RAFT
from jaxmvd.pipeline import RaftFlow, make_refiner
from jaxmvd.pipeline.keyframe import make_keyframe_predictor

KEYFRAMES = "152,175,197"


@pytest.fixture(scope="module")
def predicted(smoke_run, tmp_path_factory):
    """Two predict runs of the smoke checkpoint: all points, then sigma capped at the median."""
    workdir, _ = smoke_run
    out_all = tmp_path_factory.mktemp("predict_all")
    assert main(["predict", "embedded", "--checkpoint", str(workdir), "--out", str(out_all),
                 "--keyframes", KEYFRAMES, "--no-progress"]) == 0
    sigma = np.concatenate([np.load(p).ravel() for p in sorted((out_all / "uncertainty").glob("*.npy"))])
    max_sigma = float(np.median(sigma))
    out_capped = tmp_path_factory.mktemp("predict_capped")
    assert main(["predict", "embedded", "--checkpoint", str(workdir), "--out", str(out_capped),
                 "--keyframes", KEYFRAMES, "--max-sigma", str(max_sigma), "--no-progress",
                 "--no-check"]) == 0
    return workdir, out_all, out_capped, max_sigma


def test_predict_ensemble_of_a_checkpoint_with_itself_writes_its_depth_and_sigma(predicted, tmp_path,
                                                                               monkeypatch):
    """`--checkpoint A --checkpoint A`: the EnsemblePredictor path gives A's own depth and
    (metric) sigma, and records both checkpoints; the two members share one DIS flow
    computation per keyframe and one compiled executable."""
    import jaxmvd.inference.predict as predict_module

    workdir, out_single, _, _ = predicted
    out = tmp_path / "ensemble"
    keyframes = KEYFRAMES.split(",")[:2]
    flow_calls = []
    real_flows = predict_module.compute_flows
    monkeypatch.setattr(predict_module, "compute_flows",
                        lambda *a, **k: flow_calls.append(1) or real_flows(*a, **k))
    monkeypatch.setattr(predict_module, "_EXECUTABLES", {})
    assert main(["predict", "embedded", "--checkpoint", str(workdir), "--checkpoint", str(workdir),
                 "--out", str(out), "--keyframes", ",".join(keyframes), "--no-progress", "--no-check",
                 "--no-panels"]) == 0
    assert len(flow_calls) == len(keyframes) and len(predict_module._EXECUTABLES) == 1
    names = open_sequence(EMBEDDED_SAMPLE).names
    for sub in ("depth", "uncertainty"):
        for name in (names[int(k)] for k in keyframes):
            np.testing.assert_allclose(np.load(out / sub / f"{name}.npy"),
                                       np.load(out_single / sub / f"{name}.npy"), rtol=1e-5, atol=1e-6)
    assert json.loads((out / "settings.json").read_text())["extra"]["checkpoint"] == [str(workdir)] * 2


def test_predict_applies_the_checkpoint_sigma_calibration_unless_told_not_to(predicted, tmp_path):
    """The smoke run fitted a sigma scale on held-out frames and stored it beside its checkpoint;
    predict's sigma is the raw one times that scale, and --no-calibration gives the raw one."""
    workdir, out_all, _, _ = predicted
    calibration = json.loads((workdir / "checkpoints" / "sigma_calibration.json").read_text())
    scale = calibration["sigma_scale"]
    assert scale > 0 and calibration["pixels"] > 0 and calibration["nll"] <= calibration["nll_raw"]
    raw = tmp_path / "raw"
    keyframe = KEYFRAMES.split(",")[0]
    assert main(["predict", "embedded", "--checkpoint", str(workdir), "--out", str(raw), "--keyframes",
                 keyframe, "--no-progress", "--no-check", "--no-panels", "--no-calibration"]) == 0
    name = open_sequence(EMBEDDED_SAMPLE).names[int(keyframe)]
    np.testing.assert_allclose(np.load(out_all / "uncertainty" / f"{name}.npy"),
                               scale * np.load(raw / "uncertainty" / f"{name}.npy"), rtol=1e-5)
    np.testing.assert_array_equal(np.load(out_all / "depth" / f"{name}.npy"),
                                  np.load(raw / "depth" / f"{name}.npy"))
    assert json.loads((out_all / "settings.json").read_text())["extra"]["sigma_scale"] == [scale]


def test_the_triangulation_gate_runs_in_the_refiner_the_predictor_and_predict(predicted, tmp_path):
    """--keep-triangulation TAU (load_members(keep_triangulation=...)) overrides the checkpoint's
    gate (0.2 in the smoke run, as the default): the refiner and the predictor then return the
    triangulated depth at the kept pixels and the plain refined depth elsewhere; predict records
    the gate. (Sigma's triangulation term is switched off here: it is tested below.)"""
    from jaxmvd.inference.load import load_members
    from jaxmvd.inference.predict import Predictor
    from jaxmvd.pipeline import compute_flows

    workdir, out_all, _, _ = predicted
    (default,) = load_members([workdir])
    assert default.triangulation_gate == 0.2
    (plain,) = load_members([workdir], keep_triangulation=0.0)
    (gated,) = load_members([workdir], keep_triangulation=0.3)
    plain, gated = (dataclasses.replace(m, triangulation_error_weight=0.0) for m in (plain, gated))
    assert plain.triangulation_gate == 0.0 and gated.triangulation_gate == 0.3
    seq = open_sequence(EMBEDDED_SAMPLE)
    sample = build_sample(seq, 152, [150, 151, 153, 154], plain.size)
    flows, valid = compute_flows(sample, "dis")
    args = (sample["images"][None], flows[None], valid[None], sample["K"][None], sample["rel_poses"][None])
    raw, out = plain.refiner()(*args), gated.refiner()(*args)
    kept = out["kept_triangulation"]
    assert 0 < kept.mean() < 1
    np.testing.assert_array_equal(out["depth"][-1], np.where(kept, raw["tri_depth"], raw["depth"][-1]))
    np.testing.assert_array_equal(out["log_scale"], raw["log_scale"])
    predicted_out, _ = Predictor(gated, "dis")(sample, (flows, valid))
    np.testing.assert_array_equal(predicted_out["kept_triangulation"], kept[0])
    np.testing.assert_allclose(predicted_out["depth"][-1], out["depth"][-1, 0], rtol=1e-6)
    keyframe = KEYFRAMES.split(",")[0]
    assert main(["predict", "embedded", "--checkpoint", str(workdir), "--out", str(tmp_path), "--keyframes",
                 keyframe, "--no-progress", "--no-check", "--no-panels", "--keep-triangulation", "0.3"]) == 0
    assert json.loads((tmp_path / "settings.json").read_text())["keep_triangulation"] == [0.3]
    name = seq.names[int(keyframe)]
    depths = [np.load(folder / "depth" / f"{name}.npy") for folder in (tmp_path, out_all)]
    assert not np.array_equal(*depths)


def test_the_triangulation_error_in_sigma_runs_in_the_refiner_and_the_predictor(predicted):
    """A checkpoint with model.triangulation_sigma = W: the refiner's and the predictor's sigma
    (metres) are hypot(the network's, W residual / sqrt_hessian), then the post-hoc scale; the
    depth is untouched. (W is set on the members, as checkpoints with W and without would have it.)"""
    from jaxmvd.inference.load import load_members
    from jaxmvd.inference.predict import Predictor
    from jaxmvd.pipeline import compute_flows, triangulation_error
    from jaxmvd.pipeline.keyframe import sigma_metres

    workdir = predicted[0]
    (member,) = load_members([workdir])
    plain, floored = (dataclasses.replace(member, triangulation_error_weight=w) for w in (0.0, 1.5))
    assert plain.triangulation_sigma == 0.0 and floored.triangulation_sigma == 1.5
    seq = open_sequence(EMBEDDED_SAMPLE)
    sample = build_sample(seq, 152, [150, 151, 153, 154], plain.size)
    flows, valid = compute_flows(sample, "dis")
    args = (sample["images"][None], flows[None], valid[None], sample["K"][None], sample["rel_poses"][None])
    raw, out = plain.refiner(calibrated=False)(*args), floored.refiner()(*args)
    np.testing.assert_array_equal(out["depth"], raw["depth"])
    depth = raw["depth"][-1]  # clipped to the keyframe's depth range by the refiner
    assert np.all(depth >= raw["depth_range"][:, :1, None] * (1 - 1e-6))
    error = triangulation_error(raw["tri_depth"], raw["residual"], raw["sqrt_hessian"])
    expected = floored.sigma_scale * np.hypot(sigma_metres(raw["log_scale"][-1], depth, plain.sigma_relative),
                                              1.5 * error)
    got = sigma_metres(out["log_scale"][-1], depth, floored.sigma_relative)
    np.testing.assert_allclose(got, expected, rtol=1e-4)
    assert np.mean(got > floored.sigma_scale * sigma_metres(raw["log_scale"][-1], depth, True) * 1.01) > 0.1
    predicted_out, _ = Predictor(floored, "dis")(sample, (flows, valid))
    np.testing.assert_allclose(predicted_out["log_scale"], out["log_scale"][:, 0], rtol=1e-4, atol=1e-5)


def test_predict_writes_every_file_in_agreeing_units(predicted):
    _, out, _, _ = predicted
    summary = json.loads((out / "summary.json").read_text())
    seq = open_sequence(EMBEDDED_SAMPLE)
    names = [seq.names[int(k)] for k in KEYFRAMES.split(",")]
    assert summary["frames"] == names
    for name in names:
        for sub, suffix in (("depth", ".png"), ("depth", ".npy"), ("uncertainty", ".npy"),
                            ("uncertainty", ".png"), ("panels", ".png"), ("frames", ".json")):
            assert (out / sub / f"{name}{suffix}").is_file(), (sub, name, suffix)
        metres = np.load(out / "depth" / f"{name}.npy")
        assert metres.dtype == np.float32 and np.isfinite(metres).all() and metres.min() > 0
        raw = cv2.imread(str(out / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == metres.shape
        np.testing.assert_allclose(read_depth_png(out / "depth" / f"{name}.png"), metres, atol=5e-4 + 1e-7)
        sigma = np.load(out / "uncertainty" / f"{name}.npy")
        assert sigma.shape == metres.shape and np.isfinite(sigma).all() and sigma.min() > 0
    assert set(summary["timings"]) >= {"read", "flow", "network", "write", "compile_s"}
    assert {"triangulated", "refined"} <= set(summary["metrics"])


def test_point_cloud_drops_pixels_above_max_sigma(predicted):
    _, out_all, out_capped, max_sigma = predicted
    total = sum(np.load(p).size for p in (out_all / "depth").glob("*.npy"))
    kept = sum(int((np.load(p) <= max_sigma).sum()) for p in (out_capped / "uncertainty").glob("*.npy"))
    cloud_all = PlyData.read(str(out_all / "points.ply"))["vertex"]
    cloud = PlyData.read(str(out_capped / "points.ply"))["vertex"]
    assert cloud_all.count == total
    assert cloud.count == kept and 0.3 * total < kept < 0.7 * total
    assert float(np.max(cloud["sigma"])) <= max_sigma
    xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1)
    assert np.isfinite(xyz).all() and {"red", "green", "blue"} <= set(cloud.data.dtype.names)
    # The clouds of the keyframes agree: every point lies within the scene's extent.
    poses = open_sequence(EMBEDDED_SAMPLE).cam_to_world[:, :3, 3]
    assert np.all(np.linalg.norm(xyz - poses.mean(0), axis=1) < 15.0)


def test_rerun_skips_finished_keyframes_and_redoes_a_missing_one(predicted, capsys):
    workdir, out, _, _ = predicted
    seq = open_sequence(EMBEDDED_SAMPLE)
    missing = seq.names[175]
    before = np.load(out / "depth" / f"{missing}.npy")
    (out / "frames" / f"{missing}.json").unlink()  # as if killed before this keyframe finished
    assert main(["predict", "embedded", "--checkpoint", str(workdir), "--out", str(out),
                 "--keyframes", KEYFRAMES, "--no-progress", "--no-check"]) == 0
    assert "2 of 3 keyframes already" in capsys.readouterr().out
    np.testing.assert_allclose(np.load(out / "depth" / f"{missing}.npy"), before, rtol=1e-5, atol=1e-5)
    assert main(["predict", "embedded", "--checkpoint", str(workdir), "--out", str(out),
                 "--keyframes", "10,20", "--no-progress", "--no-check"]) == 2
    assert "holds a run with other settings" in capsys.readouterr().err


def test_pose_check_flags_inverted_poses_on_the_real_sample(capsys):
    assert main(["check", "embedded"]) == 0
    assert "no problem found" in capsys.readouterr().out
    assert main(["check", "embedded", "--pose-convention", "world_to_cam"]) == 1
    assert "poses look inverted" in capsys.readouterr().out
    report = check_sequence(open_sequence(EMBEDDED_SAMPLE))
    assert report.ok and all(row["geometric"] < 0.01 for row in report.errors["as given"])


def test_pose_check_without_depth_uses_epipolar_geometry():
    seq = open_sequence(EMBEDDED_SAMPLE)
    seq.depth_paths = None  # as a COLMAP sequence: no depth
    assert check_sequence(seq).ok
    inverted = open_sequence(EMBEDDED_SAMPLE, pose_convention="world_to_cam")
    inverted.depth_paths = None
    assert any("inverted" in p for p in check_sequence(inverted).problems)


def test_check_flags_intrinsics_for_another_resolution_and_wrong_depth_scale(capsys):
    K = open_sequence(EMBEDDED_SAMPLE).intrinsics[0]
    scaled = [str(2 * K[0, 0]), str(2 * K[1, 1]), str(2 * K[0, 2]), str(2 * K[1, 2])]
    assert main(["check", "embedded", "--fx", scaled[0], "--fy", scaled[1], "--cx", scaled[2],
                 "--cy", scaled[3]]) == 1
    assert "principal point" in capsys.readouterr().out
    assert main(["check", "embedded", "--depth-scale", "100"]) == 1  # mm read as cm
    assert "wrong --depth-scale" in capsys.readouterr().out


def test_strict_refuses_a_folder_whose_frames_lack_a_file(tmp_path, capsys):
    """A frame without its depth map is left out with a warning; --strict makes it an error
    naming the file, before anything is loaded (predict's checkpoint is never opened)."""
    from jaxmvd.data import SyntheticSequence

    folder = SyntheticSequence(num_frames=8, size=(96, 128), seed=3).write_dvmvs(tmp_path / "seq")
    (folder / "depth" / "00003.png").unlink()
    with pytest.warns(UserWarning, match="left out 1 of 8 frames"):
        assert main(["check", str(folder), "--offsets", "-1", "1"]) in (0, 1)
    assert "7 frames" in capsys.readouterr().out
    assert main(["check", str(folder), "--strict"]) == 2
    assert "depth/00003.png" in capsys.readouterr().err
    assert main(["predict", str(folder), "--strict", "--checkpoint", str(tmp_path / "no_such_run"),
                 "--out", str(tmp_path / "out")]) == 2
    assert "depth/00003.png" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_predict_rejects_a_bad_keyframe_spec_before_loading_anything(tmp_path, capsys):
    missing = tmp_path / "no_such_run"  # never opened: the spec is checked first
    for spec, message in (("300,", "[300] outside the sequence's 200 frames"),
                          ("5:5", "no keyframe in the range"), ("every5", "is not a count N")):
        assert main(["predict", "embedded", "--checkpoint", str(missing), "--out", str(tmp_path / "o"),
                     "--keyframes", spec, "--no-check"]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_strict_predict_stops_on_inverted_poses(smoke_run, tmp_path):
    workdir, _ = smoke_run
    with pytest.raises(SystemExit, match="--strict"):
        main(["predict", "embedded", "--checkpoint", str(workdir), "--out", str(tmp_path / "o"),
              "--pose-convention", "world_to_cam", "--strict", "--keyframes", "100"])
    assert not (tmp_path / "o" / "depth").exists()


def test_console_script_help_on_every_subcommand(capsys):
    # The module runs as a script, and forwards evaluate to experiments/evaluate.py (a process
    # each: every start imports JAX again, ~2.5 s) ...
    for sub in ("predict", "evaluate"):
        out = subprocess.run([sys.executable, "-m", "jaxmvd.cli", sub, "--help"], capture_output=True,
                             text=True, check=True).stdout
        assert "usage" in out.lower() and len(out) > 200, sub
    # ... and every subcommand of its own has its help.
    for sub in ("predict", "fuse", "check", "convert", "prepare", "synth"):
        with pytest.raises(SystemExit) as exit_code:
            main([sub, "--help"])
        assert exit_code.value.code == 0
        out = capsys.readouterr().out
        assert "usage" in out.lower() and len(out) > 200, sub


def test_synth_textures_a_dataset_with_the_named_frames(tmp_path, capsys):
    args = ["synth", str(tmp_path / "d"), "--scenes", "1", "--frames", "3", "--size", "48", "64",
            "--no-progress"]
    assert main(args + ["--textures", "embedded:0:4"]) == 0
    assert "textured with 4 photographs of embedded:0:4" in capsys.readouterr().out
    assert main([args[0], str(tmp_path / "n"), *args[2:]]) == 0  # value noise
    photo, noise = (cv2.imread(str(tmp_path / d / "scene0000_00" / "color" / "1.jpg")) for d in ("d", "n"))
    depth = [cv2.imread(str(tmp_path / d / "scene0000_00" / "depth" / "1.png"), -1) for d in ("d", "n")]
    np.testing.assert_array_equal(*depth)  # the same room and path, other surfaces
    assert photo.shape == noise.shape == (48, 64, 3) and np.abs(photo.astype(int) - noise).mean() > 10


def test_whole_keyframe_predictor_equals_pairwise_raft_and_refiner():
    seq = open_sequence(EMBEDDED_SAMPLE)
    sample = build_sample(seq, 60, [58, 59, 61, 62], (64, 96))
    z = jnp.zeros((1, 64, 96, 3))
    raft_model = RAFT("small")
    raft = RaftFlow(raft_model, jit_init(raft_model, jax.random.key(0), z, z, iters=1), iters=3)
    drn = DRN(irm="surrogate", iterations=2, config="tiny")
    variables = jit_init(drn, jax.random.key(1), z, z, jnp.ones((1, 64, 96, 1)),
                         jnp.zeros((1, 64, 96, 2)))
    images = jnp.asarray(sample["images"])
    pairs = jax.jit(functools.partial(raft_model.apply, iters=3))(
        raft.variables, jnp.broadcast_to(images[:1], images[1:].shape), images[1:])
    for flip in (False, True):
        out = make_keyframe_predictor(drn, variables, raft, flip=flip)(sample["images"], sample["K"],
                                                                       sample["rel_poses"])
        flows = raft(sample["images"], flip=flip)
        if not flip:
            np.testing.assert_allclose(out["flows"], pairs, atol=1e-4)
        ref = make_refiner(drn, variables)(sample["images"][None], flows[None],
                                           np.ones(flows.shape[:-1], bool)[None], sample["K"][None],
                                           sample["rel_poses"][None])
        np.testing.assert_allclose(out["depth"], ref["depth"][:, 0], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out["tri_depth"], ref["tri_depth"][0], rtol=1e-5, atol=1e-5)


def test_convert_reference_drn_and_raft_into_a_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    from torch_drn_reference import ReferenceDRN, randomised
    from torchvision.models.optical_flow import raft_small

    from jaxmvd.inference.load import load_trained
    from jaxmvd.models.drn import from_reference_state_dict
    from jaxmvd.models.raft import from_torch_state_dict

    drn = randomised(ReferenceDRN())
    torch.save(drn.state_dict(), tmp_path / "drn.ckpt")
    torch.save(raft_small(weights=None).state_dict(), tmp_path / "raft.pth")
    assert main(["convert", "--drn", str(tmp_path / "drn.ckpt"), "--raft", str(tmp_path / "raft.pth"),
                 "--raft-variant", "small", "--out", str(tmp_path / "ref")]) == 0
    model, variables, meta, raft = load_trained(tmp_path / "ref")
    assert model.irm == "surrogate" and model.iterations == 7 and meta["data"]["flow"] == "raft"
    want = from_reference_state_dict({k: v.detach().numpy() for k, v in drn.state_dict().items()})
    jax.tree.map(np.testing.assert_array_equal, variables, want)
    raft_sd = {k: v.numpy() for k, v in torch.load(tmp_path / "raft.pth").items()}
    jax.tree.map(np.testing.assert_array_equal, raft.variables, from_torch_state_dict(raft_sd, "small"))
    # The meta names the RAFT folder relative to the WORKDIR: a moved WORKDIR still loads it.
    assert meta["data"]["raft"]["weights"] == "raft"
    moved = tmp_path / "elsewhere" / "ref"
    moved.parent.mkdir()
    (tmp_path / "ref").rename(moved)
    _, _, _, raft_moved = load_trained(moved)
    jax.tree.map(np.testing.assert_array_equal, raft_moved.variables, raft.variables)


@pytest.mark.parametrize("key, value, option", [("flow", "raft", "--flow"), ("size", [96, 128], "--size")])
def test_predict_ensemble_refuses_members_trained_on_other_flows_or_sizes(smoke_run, tmp_path, monkeypatch,
                                                                          key, value, option):
    """An ensemble runs every member on one flow at one size: a member trained otherwise stops the
    run with a message naming it and the option that chooses, instead of a silent mismatch."""
    import copy

    import jaxmvd.inference.load as load

    workdir, _ = smoke_run
    real, calls = load.load_trained, []

    def second_differs(path, *args, **kwargs):
        model, variables, meta, raft = real(path, *args, **kwargs)
        calls.append(path)
        if len(calls) == 2:
            meta = copy.deepcopy(meta)
            meta["data"][key] = value
        return model, variables, meta, raft

    monkeypatch.setattr(load, "load_trained", second_differs)
    with pytest.raises(SystemExit, match=rf"--checkpoint .* trained with {key} .*choose one with {option}"):
        main(["predict", "embedded", "--checkpoint", str(workdir), "--checkpoint", str(workdir),
              "--out", str(tmp_path / "out"), "--keyframes", "152,", "--no-progress", "--no-check"])
