"""Bad and unusual input a user will hit, one case per test, named in the case's own words: each
stops early naming the file, frame or setting and why, or does the right thing (docs/sequences.md
"When something is wrong"). Tiny data made in each test; the commands that need a trained
checkpoint use the shared smoke run."""

import json
import shutil

import cv2
import numpy as np
import pytest

from jaxmvd.cli import main
from jaxmvd.data import EMBEDDED_SAMPLE, SyntheticSequence, build_sample, open_sequence


@pytest.fixture(scope="module")
def synthetic():
    return SyntheticSequence(num_frames=10, size=(48, 64), seed=5)


def test_a_truncated_jpeg_is_refused_naming_the_file(synthetic, tmp_path):
    folder = synthetic.write_scannet(tmp_path / "scan")
    path = folder / "color" / "4.jpg"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # half the file: libjpeg would decode the rest grey
    seq = open_sequence(folder)
    seq[3]  # the others still read
    with pytest.raises(ValueError, match=r"color/4\.jpg is a truncated JPEG"):
        seq[4]


def test_two_files_for_one_frame_number_are_refused_naming_both(synthetic, tmp_path):
    folder = synthetic.write_7scenes(tmp_path / "seven")
    shutil.copy(folder / "frame-000003.color.png", folder / "frame-3.color.png")
    with pytest.raises(ValueError, match=r"two files for frame 3: .*frame-000003\.color\.png and "
                                         r".*frame-3\.color\.png"):
        open_sequence(folder)


def test_a_dvmvs_folder_without_k_txt_opens_with_intrinsics(synthetic, tmp_path, capsys):
    folder = synthetic.write_dvmvs(tmp_path / "dvmvs")
    K = np.loadtxt(folder / "K.txt")
    (folder / "K.txt").unlink()
    with pytest.raises(FileNotFoundError, match="K.txt not found.*--intrinsics"):
        open_sequence(folder)
    np.savetxt(tmp_path / "K_elsewhere.txt", K)
    for fmt in ("auto", "dvmvs"):
        seq = open_sequence(folder, fmt, intrinsics=tmp_path / "K_elsewhere.txt")
        assert seq.format == "dvmvs" and len(seq) == 10
        np.testing.assert_allclose(seq.intrinsics[0], K)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    assert main(["check", str(folder), "--offsets", "-1", "1", "--fx", str(fx), "--fy", str(fy),
                 "--cx", str(cx), "--cy", str(cy)]) in (0, 1)
    assert "10 frames" in capsys.readouterr().out


def test_a_malformed_camera_intrinsics_txt_is_named(synthetic, tmp_path):
    folder = synthetic.write_7scenes(tmp_path / "seven")
    (folder / "camera-intrinsics.txt").write_text("585 0 320\n0 585 two-forty\n0 0 1\n")
    with pytest.raises(ValueError, match=r"camera-intrinsics\.txt: cannot parse intrinsics"):
        open_sequence(folder)
    bad = tmp_path / "K.txt"
    bad.write_text("fx=585\n")
    with pytest.raises(ValueError, match=r"K\.txt: cannot parse intrinsics"):
        open_sequence(synthetic.write_dvmvs(tmp_path / "dvmvs"), intrinsics=bad)


def test_depth_tiff_files_are_named_as_a_format_that_is_not_read(synthetic, tmp_path):
    folder = synthetic.write_7scenes(tmp_path / "seven")
    for path in sorted(folder.glob("*.depth.png")):
        cv2.imwrite(str(path.with_suffix(".tiff")), cv2.imread(str(path), cv2.IMREAD_UNCHANGED))
        path.unlink()
    with pytest.raises(FileNotFoundError, match=r"10 depth file\(s\) such as .*frame-000000\.depth\.tiff "
                                                r"have a suffix that is not read.*16-bit PNG"):
        open_sequence(folder)


def _json_lines(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _noisy_depth(folder, noise: float, seed: int = 0) -> None:
    """A depth sensor's noise: every 7-Scenes depth map times (1 + noise * N(0, 1))."""
    rng = np.random.default_rng(seed)
    for path in sorted(folder.glob("*.depth.png")):
        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64)
        cv2.imwrite(str(path), np.round(d * (1 + noise * rng.standard_normal(d.shape))).astype(np.uint16))


def test_check_flags_inverted_short_baseline_poses_the_noisy_depth_cannot_tell_apart(tmp_path):
    from jaxmvd.inference.checks import check_sequence

    # 5 mm between frames and 3 % depth noise: a wrong pose moves the reprojected depth less than
    # the noise (geometric error 0.029 either way), while the warped colours differ 11x.
    slow = SyntheticSequence(num_frames=24, size=(96, 128), seed=2, step=0.005)
    folder = slow.write_7scenes(tmp_path / "s")
    _noisy_depth(folder, 0.03)
    assert check_sequence(open_sequence(folder)).ok
    report = check_sequence(open_sequence(folder, pose_convention="world_to_cam"))
    assert any("poses look inverted" in p for p in report.problems), report.problems


def test_depth_stored_in_centimetres_is_flagged_with_the_depth_scale_to_pass(tmp_path):
    from jaxmvd.inference.checks import check_sequence

    folder = SyntheticSequence(num_frames=24, size=(96, 128), seed=2).write_7scenes(tmp_path / "s")
    for path in sorted(folder.glob("*.depth.png")):  # millimetres -> centimetres
        cv2.imwrite(str(path), np.round(cv2.imread(str(path), cv2.IMREAD_UNCHANGED) / 10).astype(np.uint16))
    report = check_sequence(open_sequence(folder))
    assert 0.2 < report.median_depth < 0.4  # a plausible tabletop on its own
    assert any("pass --depth-scale 100 " in p for p in report.problems), report.problems


def test_repeated_keyframes_are_used_once_and_max_sigma_must_be_a_positive_number(tmp_path, capsys):
    from jaxmvd.data.keyframes import parse_keyframes

    with pytest.warns(UserWarning, match=r"keyframe\(s\) \[3\] listed more than once"):
        assert parse_keyframes("3,3,3,5", 10) == [3, 5]
    for bad in ("0", "-1", "nan", "inf"):
        with pytest.raises(SystemExit):
            main(["predict", "embedded", "--checkpoint", str(tmp_path / "never_opened"), "--out",
                  str(tmp_path / "o"), "--max-sigma", bad])
        assert "give a finite number of metres > 0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_sizes_that_are_not_multiples_or_upsample_the_images_are_refused_before_any_work(tmp_path, capsys):
    never = str(tmp_path / "never_opened")  # the checkpoint: the size is checked first
    for size, message in ((("0", "0"), "positive multiples of 16"), (("-240", "320"), "positive multiples"),
                          (("7", "9"), "e.g. 16x16"), (("2400", "3200"), "upsample them 10x"),
                          (("24000", "32000"), "larger than the 240x320 images")):
        assert main(["predict", "embedded", "--checkpoint", never, "--out", str(tmp_path / "o"),
                     "--size", *size, "--keyframes", "100,", "--no-check"]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_program_that_needs_more_memory_than_there_is_is_refused_with_the_sizes(monkeypatch):
    import jax
    import jax.numpy as jnp

    from jaxmvd.inference import predict

    compiled = jax.jit(lambda x: jnp.cumsum(x, axis=0)).lower(jnp.zeros((256, 256))).compile()
    predict.check_memory(compiled, "a test program")  # fits
    monkeypatch.setattr(predict, "_available_memory", lambda: 1000)
    with pytest.raises(ValueError, match=r"a test program needs 0\.0 GiB, and 0\.0 GiB is available: use a "
                                         r"smaller --size"):
        predict.check_memory(compiled, "a test program")


def test_offsets_beyond_a_two_frame_sequence_and_an_out_that_is_a_file_are_clear_errors(tmp_path, capsys):
    folder = SyntheticSequence(num_frames=2, size=(64, 96), seed=1).write_dvmvs(tmp_path / "two")
    never = str(tmp_path / "never_opened")
    for offsets in (["100"], ["-2", "-1", "1", "2"]):
        assert main(["predict", str(folder), "--checkpoint", never, "--out", str(tmp_path / "o"),
                     "--offsets", *offsets, "--no-check"]) == 2
        assert "no keyframe of a sequence of 2 frames has views with offsets" in capsys.readouterr().err
    (tmp_path / "a_file").write_text("")
    with pytest.raises(SystemExit, match="is a file, not a folder"):
        main(["predict", str(folder), "--checkpoint", never, "--out", str(tmp_path / "a_file")])


def _static(num_frames=10, size=(64, 96), seed=1, frames=None):
    """A synthetic sequence whose camera stands still at `frames` (all of them by default)."""
    syn = SyntheticSequence(num_frames=num_frames, size=size, seed=seed)
    frames = range(num_frames) if frames is None else frames
    first = min(frames)
    for i in frames:
        syn.cam_to_world[i] = syn.cam_to_world[first]
    return syn


def test_evaluate_on_an_rgb_only_or_a_zero_parallax_sequence_says_why(tmp_path, capsys):
    folder = _static().write_dvmvs(tmp_path / "static")
    assert main(["evaluate", str(folder), "--offsets", "-1", "1", "--size", "64", "96", "--keyframes", "3",
                 "--out", str(tmp_path / "figs")]) == 2
    assert "no parallax between the keyframes and their views" in capsys.readouterr().err
    shutil.rmtree(folder / "depth")
    assert main(["evaluate", str(folder), "--offsets", "-1", "1", "--size", "64", "96"]) == 2
    assert "has no depth maps: evaluation scores against ground-truth depth" in capsys.readouterr().err


def test_a_corrupt_cache_shard_is_named_and_the_next_prepare_writes_it_again(tmp_path):
    from experiments.configs import smoke
    from jaxmvd.data.synthetic import write_dataset
    from jaxmvd.train.prepare import PreparedCache, prepare
    from jaxmvd.train.settings import settings_from_dict

    root = tmp_path / "synth"
    write_dataset(root, 2, 6, (32, 48), seed=0, progress=False)
    c = smoke.get_config().to_dict()
    c["data"].update(train=f"dataset:{root}::2", eval="", size=(32, 48))
    d = settings_from_dict(c).data
    directory = prepare(d.train, d, tmp_path / "cache", progress=False).directory
    cache = PreparedCache(directory)
    before = [cache[i]["tri_depth"] for i in range(len(cache))]
    shard = cache.shards[1]
    data = bytearray(shard.read_bytes())
    start = len(data) // 10  # bytes overwritten inside the first record's chunk
    data[start: start + 64] = np.random.default_rng(0).integers(0, 256, 64, dtype=np.uint8).tobytes()
    shard.write_bytes(bytes(data))
    damaged = rf"cannot be read .*damaged shard\(s\): .*{shard.name} \(its bytes changed"
    with pytest.raises(ValueError, match=damaged):
        for i in range(len(PreparedCache(directory))):
            PreparedCache(directory)[i]
    with pytest.warns(UserWarning, match=rf"1 damaged shard\(s\) deleted.*{shard.name}: its bytes changed"):
        summary = prepare(d.train, d, tmp_path / "cache", progress=False)
    assert summary.prepared_now == 1
    cache = PreparedCache(directory)
    for i, tri in enumerate(before):
        np.testing.assert_array_equal(cache[i]["tri_depth"], tri)
    shard.write_bytes(shard.read_bytes()[:-100])  # truncated
    with pytest.warns(UserWarning, match=r"bytes, written as"):
        assert prepare(d.train, d, tmp_path / "cache", progress=False).prepared_now == 1


def _predict(workdir, sequence, out, *extra):
    return main(["predict", str(sequence), "--checkpoint", str(workdir), "--out", str(out), "--no-progress",
                 "--no-panels", *extra])


def test_predict_into_a_folder_of_another_sequence_calibration_or_pose_convention_refuses_naming_it(
        smoke_run, tmp_path, capsys):
    workdir, _ = smoke_run
    out = tmp_path / "out"
    args = ("--keyframes", "152,", "--no-check")
    assert _predict(workdir, "embedded", out, *args) == 0
    names = open_sequence(EMBEDDED_SAMPLE).names
    depth = np.load(out / "depth" / f"{names[152]}.npy")
    capsys.readouterr()
    for extra, named in ((("--fx", "200", "--fy", "200", "--cx", "160", "--cy", "120"), "the intrinsics"),
                         (("--pose-convention", "world_to_cam"), "the poses"),
                         (("--keep-triangulation", "0.05"), "the checkpoint")):
        assert _predict(workdir, "embedded", out, *args, *extra) == 2
        err = capsys.readouterr().err
        assert "holds a run with other settings" in err and named in err, err
    # Another scene whose frames have the embedded sample's names: its keyframe 2 is also names[152].
    other = SyntheticSequence(num_frames=5, size=(64, 96), seed=1)
    folder = tmp_path / "other"
    (folder / "images").mkdir(parents=True)
    for i, name in enumerate(names[150:155]):
        cv2.imwrite(str(folder / "images" / f"{name}.png"), other[i].image[:, :, ::-1])
    np.savetxt(folder / "K.txt", other.K)
    np.savetxt(folder / "poses.txt", other.cam_to_world.reshape(5, 16))
    assert _predict(workdir, folder, out, "--keyframes", "2,", "--offsets", "-1", "1", "--no-check") == 2
    assert "the sequence (its folder)" in capsys.readouterr().err
    # Nothing was overwritten; the same command still continues.
    np.testing.assert_array_equal(np.load(out / "depth" / f"{names[152]}.npy"), depth)
    assert _predict(workdir, "embedded", out, *args) == 0
    assert "1 of 1 keyframes already" in capsys.readouterr().out


def test_a_static_camera_without_gt_gets_unknown_sigma_and_no_points(smoke_run, tmp_path, capsys):
    from plyfile import PlyData

    workdir, _ = smoke_run
    folder = _static().write_dvmvs(tmp_path / "static")
    shutil.rmtree(folder / "depth")
    out = tmp_path / "out"
    assert _predict(workdir, folder, out, "--keyframes", "3,6", "--offsets", "-1", "1", "--no-check",
                    "--max-sigma", "0.3") == 0
    assert "nothing triangulated" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == ["00003", "00006"] and summary["point_cloud"]["points"] == 0
    for name in summary["frames"]:
        record = json.loads((out / "frames" / f"{name}.json").read_text())
        assert record["sigma_unknown"] and record["triangulated_pct"] == 0 and record["kept_pct"] == 0
        # sigma at least the depth range's width: 0.05-5 x the keyframe's scale (1 without parallax)
        assert np.load(out / "uncertainty" / f"{name}.npy").min() >= 4.95 * 0.999
    assert not (out / "points.ply").exists() or len(PlyData.read(out / "points.ply")["vertex"]) == 0


def test_identical_poses_with_gt_predict_goes_on_past_them_and_check_names_them(smoke_run, tmp_path, capsys):
    workdir, _ = smoke_run
    folder = _static(frames=range(3, 8)).write_dvmvs(tmp_path / "paused")
    assert main(["check", str(folder), "--offsets", "-1", "1"]) == 1
    printed = capsys.readouterr().out
    assert "every view has the keyframe's own camera centre" in printed
    assert "run(s) of frames share one pose: 00003..00007 (5 frames)" in printed
    out = tmp_path / "out"
    assert _predict(workdir, folder, out, "--keyframes", "5,8", "--offsets", "-1", "1", "--no-check") == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == ["00005", "00008"]
    paused, moving = (json.loads((out / "frames" / f"{n}.json").read_text()) for n in summary["frames"])
    assert set(paused["metrics"]) == {"refined_dense"} and paused["sigma_unknown"]
    assert set(moving["metrics"]) == {"triangulated", "refined", "refined_dense"}
    assert summary["metrics_keyframes"] == {"triangulated": 1, "refined": 1, "refined_dense": 2}


class _SigintWhenCollected:
    """Sends Ctrl-C to this process from inside its own __del__, as when the signal lands in a
    garbage-collection callback (JAX's): Python's default handler then raises KeyboardInterrupt
    inside __del__, which prints "Exception ignored" and is lost."""

    def __del__(self):
        import os
        import signal

        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(200_000):  # the Python-level handler runs here, inside __del__
            pass


def test_the_first_ctrl_c_in_predict_stops_after_the_keyframe_and_the_rerun_continues(
        smoke_run, tmp_path, monkeypatch, capsys):
    import gc

    from jaxmvd.inference.predict import Predictor

    workdir, _ = smoke_run
    call = Predictor.__call__
    calls = []

    def interrupted_once(self, sample, flows=None, **kwargs):
        out = call(self, sample, flows, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            _SigintWhenCollected()  # collected at once: Ctrl-C inside __del__
            gc.collect()
        return out

    monkeypatch.setattr(Predictor, "__call__", interrupted_once)
    out = tmp_path / "out"
    args = ("--keyframes", "150,152,154", "--no-check")
    assert _predict(workdir, "embedded", out, *args) == 130
    assert "stopping after this keyframe" in capsys.readouterr().out
    assert len(list((out / "frames").glob("*.json"))) == 1 and not (out / "summary.json").exists()
    monkeypatch.setattr(Predictor, "__call__", call)
    assert _predict(workdir, "embedded", out, *args) == 0
    assert "1 of 3 keyframes already" in capsys.readouterr().out
    assert len(json.loads((out / "summary.json").read_text())["frames"]) == 3


# --- what the defaults broke: data loss, view counts, zero parallax, faults -------------------

def _dvmvs_copy_of_the_embedded_sample(tmp_path, frames=slice(140, 200)):
    """Frames of the embedded sample as a DeepVideoMVS folder that is not in the catalogue, so
    that commands choose its views from the poses (the `baseline` policy) as for a user's folder."""
    seq = open_sequence(EMBEDDED_SAMPLE)
    folder = tmp_path / "holo"
    for sub in ("images", "depth"):
        (folder / sub).mkdir(parents=True)
    for image, depth in zip(seq.image_paths[frames], seq.depth_paths[frames]):
        shutil.copy(image, folder / "images")
        shutil.copy(depth, folder / "depth")
    shutil.copy(EMBEDDED_SAMPLE / "K.txt", folder)
    np.savetxt(folder / "poses.txt", seq.cam_to_world[frames].reshape(-1, 16))
    return folder


@pytest.mark.parametrize("layout", ["scannet", "dvmvs"])
def test_predict_refuses_an_out_in_the_sequence_folder_and_leaves_its_depth_as_it_was(tmp_path, capsys,
                                                                                      layout):
    syn = SyntheticSequence(num_frames=6, size=(64, 96), seed=1)
    folder = getattr(syn, f"write_{layout}")(tmp_path / layout)
    before = {p: p.read_bytes() for p in sorted((folder / "depth").iterdir())}
    (tmp_path / "link").symlink_to(folder)
    never = str(tmp_path / "never_opened")
    for out in (folder, folder / "depth", tmp_path / "link" / "predictions"):
        assert main(["predict", str(folder), "--checkpoint", never, "--out", str(out), "--offsets", "-1", "1",
                     "--no-check"]) == 2
        err = capsys.readouterr().err
        assert "a folder the sequence reads from" in err and str(folder.resolve()) in err, err
    assert {p: p.read_bytes() for p in sorted((folder / "depth").iterdir())} == before
    from jaxmvd.inference.outputs import refuse_inputs, sequence_inputs

    _, protected = sequence_inputs(open_sequence(folder))
    depth_file = next(iter(before))
    with pytest.raises(ValueError, match="is one of the sequence's input files"):
        refuse_inputs([tmp_path / "elsewhere.png", depth_file], protected)


def test_default_predict_and_adapt_run_keyframes_with_different_view_counts_in_one_program(
        smoke_run, tmp_path, monkeypatch, capsys):
    """The `baseline` policy gives the keyframes of the HoloLens sample 2 to 4 views: they are
    padded to one count (one compilation), and padding changes no output."""
    import jaxmvd.inference.predict as predict_module
    from jaxmvd.data import build_sample
    from jaxmvd.inference.load import load_members
    from jaxmvd.inference.predict import Predictor

    workdir, _ = smoke_run
    folder = _dvmvs_copy_of_the_embedded_sample(tmp_path)
    monkeypatch.setattr(predict_module, "_EXECUTABLES", {})
    out = tmp_path / "out"
    assert _predict(workdir, folder, out, "--keyframes", "10:60:10", "--no-check") == 0
    assert "views chosen from the poses" in capsys.readouterr().out
    views = [len(json.loads(p.read_text())["views"]) for p in sorted((out / "frames").glob("*.json"))]
    assert len(views) == 5 and len(set(views)) > 1, views
    assert len(predict_module._EXECUTABLES) == 1
    # Padding a keyframe's 2 views to 4 gives its unpadded outputs.
    predictor = Predictor(load_members([workdir])[0], "dis")
    sample = build_sample(open_sequence(folder), 20, [18, 22], (64, 96))
    padded, _ = predictor(sample, num_views=4)
    plain, _ = predictor(sample)
    for key in ("depth", "log_scale", "tri_depth"):
        np.testing.assert_allclose(padded[key], plain[key], rtol=1e-5, atol=1e-6)
    # (test_adapt's batch, crop and view count: its compiled step serves both)
    assert main(["adapt", str(folder), "--checkpoint", str(workdir), "--workdir", str(tmp_path / "adapted"),
                 "--keyframes", "10:60:10", "--steps", "2", "--crop", "32", "48", "--batch-size", "2",
                 "--no-progress"]) == 0


def test_copied_poses_give_no_triangulation_unknown_sigma_and_no_points(smoke_run, tmp_path, capsys):
    """Every frame with one pose, moving images: the views have no baseline, so nothing is
    triangulated (it was 1e-15 m with a sigma of 1e-16 m), and adapt has nothing to learn."""
    workdir, _ = smoke_run
    folder = _dvmvs_copy_of_the_embedded_sample(tmp_path, slice(140, 160))
    poses = np.loadtxt(folder / "poses.txt")
    np.savetxt(folder / "poses.txt", np.repeat(poses[:1], len(poses), 0))
    out = tmp_path / "out"
    assert _predict(workdir, folder, out, "--keyframes", "5,10", "--offsets", "-1", "1", "--no-check") == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["point_cloud"]["points"] == 0 and summary["coverage"]["triangulated_pct"] == 0
    for name in summary["frames"]:
        assert json.loads((out / "frames" / f"{name}.json").read_text())["sigma_unknown"]
    capsys.readouterr()
    assert _predict(workdir, folder, tmp_path / "out2", "--keyframes", "5,10", "--no-check") == 2
    err = capsys.readouterr().err
    assert "one and the same camera position" in err and "--offsets" not in err
    assert main(["adapt", str(folder), "--checkpoint", str(workdir), "--workdir", str(tmp_path / "a"),
                 "--keyframes", "5,10", "--offsets", "-1", "1", "--steps", "2", "--no-progress"]) == 2
    assert "nothing to adapt to" in capsys.readouterr().err


def test_views_nearer_than_the_parallax_floor_are_left_out():
    from jaxmvd.pipeline.views import MIN_PARALLAX_RATIO, parallax_views

    poses = np.repeat(np.eye(4)[None], 4, 0)
    poses[1, 0, 3] = 0.5 * MIN_PARALLAX_RATIO * 2.0  # half the floor at a 2 m scene depth
    poses[2, 0, 3] = 2.0 * MIN_PARALLAX_RATIO * 2.0
    np.testing.assert_array_equal(parallax_views(poses, 0, [1, 2, 3], 2.0), [False, True, False])
    np.testing.assert_array_equal(parallax_views(poses, 0, [1, 2, 3], None), [True, True, False])


def test_photometric_share_is_zero_where_no_view_differs_from_its_keyframe():
    from jaxmvd.train.adapt import photometric_share

    syn = SyntheticSequence(num_frames=3, size=(48, 64), seed=2)
    sample = build_sample(syn, 1, [0, 2], (48, 64))
    moving = {"tri_depth": sample["gt_depth"][None, ..., None], "image": sample["images"][None, 0],
              "views": sample["images"][None, 1:], "K": sample["K"][None],
              "rel_poses": sample["rel_poses"][None], "view_valid": np.ones((1, 2), bool)}
    assert photometric_share(moving) > 0.3
    static = {**moving, "views": np.repeat(sample["images"][None, :1], 2, 1)}
    assert photometric_share(static) == 0.0
    padded = {**moving, "view_valid": np.array([[True, False]])}
    assert 0 < photometric_share(padded) <= photometric_share(moving) + 1e-6


def test_an_unreadable_settings_file_is_named_and_writes_leave_no_half_file(smoke_run, tmp_path, capsys,
                                                                           monkeypatch):
    from jaxmvd.inference import outputs

    workdir, _ = smoke_run
    out = tmp_path / "out"
    out.mkdir()
    (out / "settings.json").write_text("")  # what a full disk left before writes were atomic
    assert _predict(workdir, "embedded", out, "--keyframes", "152,", "--no-check") == 2
    assert f"{out / 'settings.json'} (the settings of the run in this folder) cannot be read" in \
        capsys.readouterr().err

    def full_disk(self, text, *a, **k):
        raise OSError(28, "No space left on device", str(self))

    monkeypatch.setattr(type(out), "write_text", full_disk)
    with pytest.raises(OSError, match="No space left"):
        outputs.write_json(tmp_path / "new" / "summary.json", {"a": 1})
    assert list((tmp_path / "new").iterdir()) == []


def test_faults_found_before_the_work_name_the_path(tmp_path, capsys):
    (tmp_path / "a_file").write_text("")
    folder = SyntheticSequence(num_frames=4, size=(64, 96), seed=1).write_dvmvs(tmp_path / "seq")
    never = str(tmp_path / "never_opened")
    assert main(["predict", str(folder), "--checkpoint", never, "--out", str(tmp_path / "a_file" / "x"),
                 "--offsets", "-1", "1"]) == 2
    assert "cannot write there" in capsys.readouterr().err
    assert main(["check", str(folder), "--offsets", "100"]) == 2
    assert "no keyframe of a sequence of 4 frames has views with offsets (100,)" in capsys.readouterr().err
    assert main(["check", str(folder), "--format", "colmap"]) == 2
    assert "not a COLMAP text model" in capsys.readouterr().err
    assert main(["evaluate", str(folder), "--json", str(tmp_path / "a_file" / "x.json")]) == 2
    assert "--json" in capsys.readouterr().err


def test_a_second_predict_into_a_folder_being_written_is_refused(smoke_run, tmp_path, capsys):
    from jaxmvd.inference.outputs import folder_lock

    workdir, _ = smoke_run
    out = tmp_path / "out"
    with folder_lock(out):
        assert _predict(workdir, "embedded", out, "--keyframes", "152,", "--no-check") == 2
    assert "another predict is writing here" in capsys.readouterr().err
    assert _predict(workdir, "embedded", out, "--keyframes", "152,", "--no-check") == 0


def test_inverted_poses_draw_no_depth_scale_advice():
    from jaxmvd.inference.checks import check_sequence

    report = check_sequence(open_sequence(EMBEDDED_SAMPLE, pose_convention="world_to_cam"))
    assert any("poses look inverted" in p for p in report.problems)
    assert not any("--depth-scale" in p for p in report.problems), report.problems
