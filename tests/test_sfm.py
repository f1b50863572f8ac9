"""Poses from images alone (`jaxmvd poses`, pycolmap): the path against the given poses, predict on
the result against GT depth, the Sim(3) alignment, and the inputs it refuses. Skips without
pycolmap (the sfm extra)."""

import json
import shutil

import cv2
import numpy as np
import pytest

from jaxmvd.cli import main
from jaxmvd.data import EMBEDDED_SAMPLE, open_sequence
from jaxmvd.sfm import trajectory_error, umeyama

FRAMES = slice(100, 120)  # 20 frames of the embedded sample, 1 m of camera path


def _images(tmp_path, frames=FRAMES, name="photos"):
    seq = open_sequence(EMBEDDED_SAMPLE)
    folder = tmp_path / name
    folder.mkdir()
    for path in seq.image_paths[frames]:
        shutil.copy(path, folder)
    return seq, folder


def test_umeyama_recovers_a_similarity_and_the_ate_of_a_scaled_path_is_zero():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(30, 3))
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    moved = 2.5 * points @ rotation.T + [1.0, -2.0, 0.5]
    sim = umeyama(points, moved)
    np.testing.assert_allclose([sim.scale], [2.5], rtol=1e-9)
    np.testing.assert_allclose(sim.rotation, rotation, atol=1e-9)
    poses = np.repeat(np.eye(4)[None], 30, 0)
    poses[:, :3, 3] = points
    scaled = poses.copy()
    scaled[:, :3, 3] *= 0.1  # the same path in other units
    err = trajectory_error(scaled, poses)
    assert err["ate_rmse"] < 1e-9 and err["scale"] == pytest.approx(10.0)
    assert err["rpe_rotation_median_deg"] < 1e-6
    # A small rotation error survives rotations rounded slightly off SO(3) (as a file leaves them).
    turned = poses.copy()
    for i in range(1, 30, 2):  # every other camera turned 0.1 deg about z: each step errs by 0.1 deg
        a = np.radians(0.1)
        turned[i, :3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    turned[:, :3, :3] *= 1.000001
    err = trajectory_error(turned, poses)
    assert err["rpe_rotation_median_deg"] == pytest.approx(0.1, rel=1e-3)
    with pytest.raises(ValueError, match="on one line"):
        umeyama(np.outer(np.arange(5.0), [1, 0, 0]), np.outer(np.arange(5.0), [0, 1, 0]))


def test_poses_for_20_frames_then_predict_match_the_given_poses_and_the_gt_depth(smoke_run, tmp_path, capsys):
    pytest.importorskip("pycolmap")
    from jaxmvd.data.sample import prepare_frame

    workdir, _ = smoke_run
    given, photos = _images(tmp_path)
    K = given.intrinsics[0]
    seq_dir = tmp_path / "seq"
    assert main(["poses", str(photos), "--out", str(seq_dir), "--fx", str(K[0, 0]), "--fy", str(K[1, 1]),
                 "--cx", str(K[0, 2]), "--cy", str(K[1, 2])]) == 0
    record = json.loads((seq_dir / "jaxmvd_poses.json").read_text())
    assert record["registration_rate"] >= 0.95 and record["scale"].startswith("unknown")
    seq = open_sequence(seq_dir)
    assert seq.format == "colmap" and seq.units.startswith("unknown")
    index = {name: i for i, name in enumerate(given.names)}
    reference = given.cam_to_world[[index[n] for n in seq.names]]
    err = trajectory_error(seq.cam_to_world, reference)
    assert err["ate_pct_of_path"] < 5.0 and err["rpe_rotation_median_deg"] < 1.0, err
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["predict", str(seq_dir), "--checkpoint", str(workdir), "--out", str(out), "--keyframes",
                 "4:16:4", "--offsets", "-2", "-1", "1", "2", "--no-progress", "--no-panels"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["units"].startswith("unknown")
    assert b"jaxmvd units: unknown" in (out / "points.ply").read_bytes()[:400]
    # The same keyframes and views with the given poses: the depth in the reconstruction's units
    # times the Sim(3)'s scale is that depth, and as far from the GT.
    keyframes = ",".join(str(index[name]) for name in summary["frames"])
    assert main(["predict", "embedded", "--checkpoint", str(workdir), "--out", str(tmp_path / "given"),
                 "--keyframes", keyframes, "--no-progress", "--no-panels", "--no-check"]) == 0
    ratios, errors = [], {"sfm": [], "given": []}
    for name in summary["frames"]:
        depth = np.load(out / "depth" / f"{name}.npy") * err["scale"]
        reference = np.load(tmp_path / "given" / "depth" / f"{name}.npy")
        ratios.append(np.median(depth / reference))
        _, _, gt = prepare_frame(given[index[name]], depth.shape)
        for key, d in (("sfm", depth), ("given", reference)):
            errors[key].append(np.mean(np.abs(d - gt)[gt > 0] / gt[gt > 0]))
    assert 0.8 < np.median(ratios) < 1.25, ratios  # one scale for the path: each keyframe's differs a little
    assert np.mean(errors["sfm"]) < 1.25 * np.mean(errors["given"]) + 0.02, errors


def test_a_video_is_read_with_frames_chosen_by_motion(tmp_path):
    pytest.importorskip("pycolmap")
    seq = open_sequence(EMBEDDED_SAMPLE)
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (320, 240))
    if not writer.isOpened():
        pytest.skip("OpenCV here writes no MJPG video")
    for i in range(100, 116):
        for _ in range(3):  # each frame three times: a camera that pauses between steps
            writer.write(seq[i].image[:, :, ::-1])
    writer.release()
    K = seq.intrinsics[0]
    out = tmp_path / "seq"
    assert main(["poses", str(video), "--out", str(out), "--fx", str(K[0, 0]), "--fy", str(K[1, 1]),
                 "--cx", str(K[0, 2]), "--cy", str(K[1, 2])]) == 0
    record = json.loads((out / "jaxmvd_poses.json").read_text())
    assert 10 <= len(record["frames"]) <= 16  # the repeats are left out
    assert len(open_sequence(out)) >= 0.95 * len(record["frames"])


def test_poses_refuses_what_cannot_give_poses_naming_why(tmp_path, capsys):
    pytest.importorskip("pycolmap")
    seq = open_sequence(EMBEDDED_SAMPLE)
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(seq.image_paths[0], one)
    assert main(["poses", str(one), "--out", str(tmp_path / "o1")]) == 2
    assert "1 frame(s); structure from motion needs at least 2" in capsys.readouterr().err
    still = tmp_path / "still"
    still.mkdir()
    for i in range(6):
        shutil.copy(seq.image_paths[50], still / f"{i:03d}.jpg")
    assert main(["poses", str(still), "--out", str(tmp_path / "o2")]) == 2
    assert "all 6 frames show the same view" in capsys.readouterr().err
    blank = tmp_path / "blank"
    blank.mkdir()
    rng = np.random.default_rng(0)
    for i in range(6):  # a grey wall with a little sensor noise, moving
        image = np.full((240, 320, 3), 128, np.uint8)
        image[:, 40 * i: 40 * i + 8] = 140
        cv2.imwrite(str(blank / f"{i:03d}.png"), image + rng.integers(0, 2, image.shape, dtype=np.uint8))
    assert main(["poses", str(blank), "--out", str(tmp_path / "o3")]) == 2
    assert "no texture to match" in capsys.readouterr().err
    (tmp_path / "broken.mp4").write_text("not a video")
    assert main(["poses", str(tmp_path / "broken.mp4"), "--out", str(tmp_path / "o4")]) == 2
    assert "cannot open the video" in capsys.readouterr().err


def test_a_reconstruction_in_two_parts_names_them_and_keeps_the_largest_when_asked(tmp_path, capsys):
    pytest.importorskip("pycolmap")
    seq = open_sequence(EMBEDDED_SAMPLE)
    folder = tmp_path / "two_rooms"
    folder.mkdir()
    for j, i in enumerate(range(100, 110)):  # two stretches of the walk that see different walls
        shutil.copy(seq.image_paths[i], folder / f"a{j:02d}.jpg")
    for j, i in enumerate(range(170, 178)):
        shutil.copy(seq.image_paths[i], folder / f"b{j:02d}.jpg")
    assert main(["poses", str(folder), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "the reconstruction split into" in err and "part 1: a00.jpg..a09.jpg (10); part 2: b0" in err, err
    assert main(["poses", str(folder), "--out", str(tmp_path / "o"), "--keep-largest"]) == 0
    assert len(open_sequence(tmp_path / "o")) == 10


def test_predict_on_photos_without_poses_says_how_to_get_them(tmp_path, capsys):
    _, photos = _images(tmp_path, slice(0, 4))
    assert main(["predict", str(photos), "--checkpoint", str(tmp_path / "never"), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "holds 4 images but no poses" in err and "jaxmvd poses" in err and "--poses sfm" in err
