"""Readers on the real samples and on written fixtures, the sample builder, bad input."""

import dataclasses
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import shared_sequence

from jaxmvd.data import (
    EMBEDDED_SAMPLE,
    SAMPLE_KEYS,
    SyntheticSequence,
    build_sample,
    open_sequence,
    photometric_error,
)
from jaxmvd.data.catalog import open_named
from jaxmvd.data.keyframes import FrameRange
from jaxmvd.geometry import select_frames
from jaxmvd.train.data import training_examples, triangulated_keyframes
from jaxmvd.train.settings import DataSettings


@pytest.fixture(scope="module")
def synthetic():
    return SyntheticSequence(num_frames=8, size=(96, 128), seed=3)


def _check_frame(frame, has_depth=True):
    assert frame.image.dtype == np.uint8 and frame.image.ndim == 3 and frame.image.shape[2] == 3
    assert frame.cam_to_world.shape == (4, 4) and frame.cam_to_world.dtype == np.float64
    assert frame.K.shape == (3, 3) and frame.K.dtype == np.float64
    if has_depth:
        assert frame.depth.dtype == np.float32 and frame.depth.min() >= 0 and (frame.depth > 0).any()


def _photometric_margin(seq, ref, view):
    sample = build_sample(seq, ref, [view], (240, 320))
    right, inverted = photometric_error(sample), photometric_error(sample, invert_pose=True)
    assert right < 0.7 * inverted, (right, inverted)
    return right, inverted


@pytest.mark.parametrize(
    "name, fmt, n, image_hw, depth_hw, pairs",
    [
        ("hololens_dvmvs", "dvmvs", 200, (360, 540), (360, 540), [(10, 11), (100, 102)]),
        ("7scenes_redkitchen", "7scenes", 500, (480, 640), (480, 640), [(10, 14), (300, 305)]),
        ("scannet_scene0707_00", "scannet", 3, (968, 1296), (480, 640), [(0, 2)]),
    ],
)
def test_real_samples_open_with_auto(name, fmt, n, image_hw, depth_hw, pairs):
    seq = open_sequence(shared_sequence(name), format="auto")
    assert seq.format == fmt and len(seq) == n
    frame = seq[0]
    _check_frame(frame)
    assert frame.image.shape[:2] == image_hw and frame.depth.shape == depth_hw
    for ref, view in pairs:
        _photometric_margin(seq, ref, view)


def test_7scenes_masks_65535():
    seq = open_sequence(shared_sequence("7scenes_redkitchen"))
    index = next(i for i, path in enumerate(seq.depth_paths)
                 if (cv2.imread(str(path), cv2.IMREAD_UNCHANGED) == 65535).any())
    depth = seq[index].depth
    assert 0 < depth.max() < 10.0  # 65535 mm would read as 65.5 m


def test_catalogue_opens_7scenes_with_the_colour_camera():
    """The kitchen's camera-intrinsics.txt is the depth camera's (fx 585). The colour images fit
    the Kinect colour camera's nominal 525: GT depth then warps neighbour colours onto the
    keyframe clearly better."""
    path = shared_sequence("7scenes_redkitchen")
    seq, offsets = open_named("7scenes_redkitchen")
    assert offsets == (-6, -3, 3, 6)
    assert seq[0].K[0, 0] == 525 and seq[0].depth_K[0, 0] == 585
    as_file = open_sequence(path)
    pairs = [(50, 53), (100, 105), (300, 306), (420, 425), (480, 484)]
    ours = [photometric_error(build_sample(seq, r, [v], (240, 320))) for r, v in pairs]
    theirs = [photometric_error(build_sample(as_file, r, [v], (240, 320))) for r, v in pairs]
    assert np.median(ours) < 0.85 * np.median(theirs), (ours, theirs)
    # The depth camera sees less than the colour camera: the resampled GT has an empty border.
    gt = build_sample(seq, 50, [53], (240, 320))["gt_depth"]
    assert not gt[:, :10].any() and not gt[:, -10:].any() and (gt[:, 40:280] > 0).mean() > 0.5
    # The same folder given by its path is the same data.
    by_path, by_path_offsets = open_named(str(path))
    assert by_path[0].K[0, 0] == 525 and by_path_offsets == offsets
    # Given intrinsics replace the catalogue's.
    given, _ = open_named("7scenes_redkitchen", intrinsics=path / "camera-intrinsics.txt")
    assert given[0].K[0, 0] == 585


def test_triangulation_cache_is_keyed_by_calibration(tmp_path, synthetic):
    root = synthetic.write_7scenes(tmp_path / "seq")
    cache = tmp_path / "cache"
    kwargs = dict(size=(48, 64), policy="fixed", offsets=(-1, 1), num_views=2, flow="gt",
                  normals="tri_depth", cache_dir=cache, progress=False)
    first = triangulated_keyframes(FrameRange(str(root), 0, 4), **kwargs)
    K = synthetic.K.copy()
    K[0, 0] *= 1.1
    np.savetxt(root / "camera-intrinsics.txt", K)
    second = triangulated_keyframes(FrameRange(str(root), 0, 4), **kwargs)
    assert len(list(cache.iterdir())) == 2  # a stale triangulation is never reused
    assert not np.allclose(first["K"], second["K"])
    again = triangulated_keyframes(FrameRange(str(root), 0, 4), **kwargs)
    np.testing.assert_array_equal(again["tri_depth"], second["tri_depth"])


def test_train_offsets_triangulate_each_keyframe_once_per_view_set(tmp_path, synthetic):
    root = synthetic.write_7scenes(tmp_path / "seq")
    sets = ((-1, 1), (-2, 2), (1, 2))
    d = DataSettings(train=(FrameRange(str(root), 0, 8),), eval=(), size=(48, 64), offsets=(-1, 1),
                     num_views=2, flow="gt", train_offsets=sets)
    examples = training_examples(d.train, d, tmp_path / "cache", progress=False)
    # Keyframes 1-6 with (-1, 1), 2-5 with (-2, 2) and 2-5 with (1, 2) (the margin is the largest offset).
    assert len(examples["image"]) == 6 + 4 + 4 and (examples["range"] == 0).all()
    assert len(list((tmp_path / "cache").iterdir())) == 3
    expected = [(ref, [ref + o for o in offsets]) for offsets, refs in zip(sets, (range(1, 7), range(2, 6),
                                                                                    range(2, 6)))
                for ref in refs]
    assert [(int(k), list(v)) for k, v in zip(examples["keyframe"], examples["views"])] == expected
    # The same image at another baseline: same GT, another triangulation.
    first, wide = 1, 6  # keyframe 2 with (-1, 1) and with (-2, 2)
    assert examples["keyframe"][first] == examples["keyframe"][wide] == 2
    np.testing.assert_array_equal(examples["gt_depth"][first], examples["gt_depth"][wide])
    assert not np.array_equal(examples["confidence"][first], examples["confidence"][wide])
    # Without them, the offsets alone.
    plain = training_examples(d.train, dataclasses.replace(d, train_offsets=()), None, progress=False)
    np.testing.assert_array_equal(plain["tri_depth"], examples["tri_depth"][:6])
    with pytest.raises(ValueError, match="2 distinct non-zero"):
        DataSettings(train=d.train, eval=(), num_views=2, train_offsets=((-1, 0),))
    with pytest.raises(ValueError, match="policy='fixed'"):
        DataSettings(train=d.train, eval=(), num_views=2, policy="adaptive", train_offsets=((-1, 1),))


def test_7scenes_split_subfolders(tmp_path):
    src = shared_sequence("7scenes_redkitchen")
    for sub in ("color", "depth", "pose"):
        (tmp_path / sub).mkdir()
    for i in range(0, 10, 2):
        stem = f"frame-{i:06d}"
        shutil.copy(src / f"{stem}.color.jpg", tmp_path / "color")
        raw = cv2.imread(str(src / f"{stem}.depth.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(tmp_path / "depth" / f"{stem}.depth.pgm"), raw)
        shutil.copy(src / f"{stem}.pose.txt", tmp_path / "pose")
    shutil.copy(src / "camera-intrinsics.txt", tmp_path)
    seq = open_sequence(tmp_path)
    flat = open_sequence(src)
    assert seq.format == "7scenes" and len(seq) == 5
    np.testing.assert_array_equal(seq[2].depth, flat[2].depth)


def test_embedded_sample():
    seq = open_sequence(EMBEDDED_SAMPLE)
    assert seq.format == "dvmvs" and len(seq) == 200
    assert (EMBEDDED_SAMPLE / "LICENSE").is_file()
    _check_frame(seq[199])
    assert seq[0].image.shape == (240, 320, 3)


def test_sample_builder_keys_and_shapes(synthetic):
    neighbours = select_frames(synthetic.cam_to_world, 4, offsets=(-2, -1, 1, 2))
    sample = build_sample(synthetic, 4, neighbours, (48, 64))
    assert set(sample) == set(SAMPLE_KEYS)
    assert sample["images"].shape == (5, 48, 64, 3) and sample["images"].dtype == np.float32
    assert sample["rel_poses"].shape == (4, 4, 4) and sample["gt_depth"].shape == (48, 64)
    assert sample["K"][0, 0] == pytest.approx(synthetic.K[0, 0] / 2)
    np.testing.assert_array_equal(sample["frame_indices"], [4, 2, 3, 5, 6])
    np.testing.assert_allclose(
        sample["rel_poses"][0],
        np.linalg.inv(synthetic.cam_to_world[2]) @ synthetic.cam_to_world[4], atol=1e-6)


def test_synthetic_photometric_check(synthetic):
    sample = build_sample(synthetic, 3, [5], (96, 128))
    assert photometric_error(sample) < 3.0 < photometric_error(sample, invert_pose=True)


def test_photograph_textures_keep_the_geometry_and_photo_consistency(synthetic):
    rng = np.random.default_rng(0)
    photos = tuple(cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (64, 48),
                              interpolation=cv2.INTER_CUBIC) for _ in range(3))
    textured = SyntheticSequence(num_frames=8, size=(96, 128), seed=3, textures=photos)
    again = SyntheticSequence(num_frames=8, size=(96, 128), seed=3, textures=photos)
    np.testing.assert_array_equal(textured[3].depth, synthetic[3].depth)  # same room, same path
    np.testing.assert_array_equal(textured[3].image, again[3].image)  # deterministic
    assert not np.array_equal(textured[3].image, synthetic[3].image)
    assert textured[3].image.std() > 10  # the photographs show, not a flat colour
    sample = build_sample(textured, 3, [5], (96, 128))
    assert photometric_error(sample) < 4.0 < photometric_error(sample, invert_pose=True)


def test_textures_are_drawn_from_the_named_frames_only():
    from jaxmvd.data.synthetic import load_textures

    photos = load_textures("embedded:0:10", count=4, longest=64)
    assert len(photos) == 4 and all(p.dtype == np.uint8 and max(p.shape[:2]) == 64 for p in photos)
    sequence, _ = open_named("embedded")
    first = cv2.resize(sequence[0].image, photos[0].shape[1::-1], interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(photos[0], first)
    with pytest.raises(ValueError, match="no frames"):
        load_textures("embedded:5:5")


def _write_tum(folder, seq):
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb, depth, gt = ["# rgb"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    from scipy.spatial.transform import Rotation

    for i in range(len(seq)):
        frame = seq[i]
        t = 100.0 + i / 30
        cv2.imwrite(str(folder / "rgb" / f"{t:.6f}.png"), frame.image[:, :, ::-1])
        cv2.imwrite(str(folder / "depth" / f"{t + 0.004:.6f}.png"),
                    np.round(frame.depth * 5000).astype(np.uint16))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        q = Rotation.from_matrix(frame.cam_to_world[:3, :3]).as_quat()
        gt.append(f"{t - 0.003:.4f} " + " ".join(f"{x:.9f}" for x in (*frame.cam_to_world[:3, 3], *q)))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (folder / name).write_text("\n".join(lines) + "\n")
    np.savetxt(folder / "K.txt", seq.K)


def test_tum_camera_from_the_folder_name_as_given_through_a_symlink(tmp_path, synthetic):
    """The Freiburg camera is read from the name the user gave, not from where a link points."""
    from jaxmvd.data.readers import TUM_INTRINSICS

    store = tmp_path / "downloads" / "a1b2c3"
    _write_tum(store, synthetic)
    (store / "K.txt").unlink()
    link = tmp_path / "rgbd_dataset_freiburg2_xyz"
    link.symlink_to(store, target_is_directory=True)
    fx, fy, cx, cy = TUM_INTRINSICS["freiburg2"]
    np.testing.assert_allclose(open_sequence(link).intrinsics[0], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    with pytest.raises(ValueError, match="TUM intrinsics unknown"):
        open_sequence(store)


def test_tum_fixture(tmp_path, synthetic):
    _write_tum(tmp_path, synthetic)
    seq = open_sequence(tmp_path)
    assert seq.format == "tum" and len(seq) == len(synthetic)
    np.testing.assert_allclose(seq.cam_to_world, synthetic.cam_to_world, atol=1e-6)
    np.testing.assert_allclose(seq[2].depth, synthetic[2].depth, atol=2e-4)
    _check_frame(seq[1])


def _write_colmap(folder, seq, model="PINHOLE", params=None, points=""):
    """A COLMAP text model of `seq`; `points`: each image's POINTS2D line (None: left out)."""
    from scipy.spatial.transform import Rotation

    (folder / "images").mkdir(parents=True)
    (folder / "sparse" / "0").mkdir(parents=True)
    k = seq.K
    if params is None and model == "PINHOLE":
        params = f"{k[0, 0]} {k[1, 1]} {k[0, 2]} {k[1, 2]}"
    elif params is None:  # SIMPLE_RADIAL with k1 = 0.1
        params = f"{k[0, 0]} {k[0, 2]} {k[1, 2]} 0.1"
    h, w = seq.size
    (folder / "sparse" / "0" / "cameras.txt").write_text(f"# cameras\n1 {model} {w} {h} {params}\n")
    lines = ["# images"]
    for i in reversed(range(len(seq))):  # COLMAP does not sort: the reader must
        frame = seq[i]
        name = f"img{i:03d}.png"
        cv2.imwrite(str(folder / "images" / name), frame.image[:, :, ::-1])
        w2c = np.linalg.inv(frame.cam_to_world)
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        lines += [f"{i + 1} {qw} {qx} {qy} {qz} {w2c[0, 3]} {w2c[1, 3]} {w2c[2, 3]} 1 {name}"]
        lines += [] if points is None else [points]
    (folder / "sparse" / "0" / "images.txt").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("points", [None, "12.5 30.25 -1 40.0 50.5 7 1.0 2.0 -1 3.5 4.5 9"])
def test_colmap_images_without_or_with_long_points2d_lines_keep_every_image(tmp_path, synthetic, points):
    """Image lines are recognised by their shape: a hand-written images.txt without the POINTS2D
    lines lost every second image when lines were paired by position."""
    _write_colmap(tmp_path, synthetic, points=points)
    seq = open_sequence(tmp_path)
    assert len(seq) == len(synthetic)
    np.testing.assert_allclose(seq.cam_to_world, synthetic.cam_to_world, atol=1e-6)


def test_colmap_camera_lines_are_checked_per_model(tmp_path, synthetic):
    k = synthetic.K
    _write_colmap(tmp_path / "full", synthetic, "FULL_OPENCV",
                  f"{k[0, 0]} {k[1, 1]} {k[0, 2]} {k[1, 2]} " + " ".join(["0"] * 8))
    np.testing.assert_allclose(open_sequence(tmp_path / "full")[0].K, k)  # zero distortion: a pinhole
    _write_colmap(tmp_path / "short", synthetic, "PINHOLE", f"{k[0, 0]} {k[1, 1]}")
    with pytest.raises(ValueError, match=r"cameras\.txt:2: camera model PINHOLE has 4 parameters, the line "
                                         r"gives 2"):
        open_sequence(tmp_path / "short")
    _write_colmap(tmp_path / "fisheye", synthetic, "OPENCV_FISHEYE",
                  f"{k[0, 0]} {k[1, 1]} {k[0, 2]} {k[1, 2]} 0 0 0 0")
    with pytest.raises(ValueError, match="OPENCV_FISHEYE is not a perspective camera"):
        open_sequence(tmp_path / "fisheye")
    with pytest.raises(FileNotFoundError, match="not a COLMAP text model"):
        open_sequence(synthetic.write_dvmvs(tmp_path / "dvmvs"), "colmap")


def test_tum_frames_without_depth_or_pose_in_time_are_counted_and_max_dt_pairs_them(tmp_path, synthetic):
    _write_tum(tmp_path, synthetic)
    depth = (tmp_path / "depth.txt").read_text().splitlines()
    shifted = [line if line.startswith("#") or i % 2 else
               f"{float(line.split()[0]) + 0.026:.6f} {line.split()[1]}" for i, line in enumerate(depth)]
    (tmp_path / "depth.txt").write_text("\n".join(shifted) + "\n")
    expected = (r"left out 4 of 8 colour frames: 4 without a depth within 0.02 s \(first at 100\.033333, "
                r"100\.100000, 100\.166667 \.\.\.\).*--max-dt")
    with pytest.warns(UserWarning, match=expected):
        assert len(open_sequence(tmp_path)) == 4
    assert len(open_sequence(tmp_path, max_dt=0.05)) == 8
    (tmp_path / "depth.txt").unlink()  # predict needs no depth
    with pytest.warns(UserWarning, match="no depth.txt: the sequence opens without depth maps"):
        seq = open_sequence(tmp_path)
    assert len(seq) == 8 and not seq.has_depth


def test_a_scannet_export_without_intrinsic_opens_with_given_intrinsics(tmp_path, synthetic):
    root = synthetic.write_scannet(tmp_path / "scan")
    shutil.rmtree(root / "intrinsic")
    with pytest.raises(FileNotFoundError, match=r"intrinsic_color\.txt not found.*--intrinsics"):
        open_sequence(root)
    k = synthetic.K
    seq = open_sequence(root, intrinsics=(k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
    assert seq.format == "scannet" and len(seq) == len(synthetic)
    np.testing.assert_allclose(seq[1].depth, synthetic[1].depth, atol=1e-3)


def test_missing_frame_files_are_named_without_placeholders(tmp_path, synthetic):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"no frames found \(files named like .*frame-000000\.color") as err:
        open_sequence(tmp_path / "empty", "7scenes")
    assert "{n" not in str(err.value)
    folder = synthetic.write_7scenes(tmp_path / "seven")
    for path in sorted(folder.glob("*.depth.png")):
        path.rename(path.with_suffix(".tiff"))
    with pytest.raises(FileNotFoundError, match=r"expected like frame-000000\.depth\.png") as err:
        open_sequence(folder)
    assert "{n" not in str(err.value)


def test_colmap_fixture(tmp_path, synthetic):
    _write_colmap(tmp_path, synthetic)
    seq = open_sequence(tmp_path)
    assert seq.format == "colmap" and len(seq) == len(synthetic) and not seq.has_depth
    np.testing.assert_allclose(seq.cam_to_world, synthetic.cam_to_world, atol=1e-6)
    np.testing.assert_allclose(seq[0].K, synthetic.K)
    _check_frame(seq[3], has_depth=False)


def test_colmap_distorted_camera_is_refused(tmp_path, synthetic):
    _write_colmap(tmp_path, synthetic, model="SIMPLE_RADIAL")
    with pytest.raises(ValueError, match="distortion"):
        open_sequence(tmp_path)


# --- bad input --------------------------------------------------------------------------------

@pytest.fixture
def dvmvs_copy(tmp_path, synthetic):
    return synthetic.write_dvmvs(tmp_path / "seq")


def test_missing_folder():
    with pytest.raises(FileNotFoundError, match="no/such"):
        open_sequence("/no/such/folder")


def test_unknown_layout(tmp_path):
    with pytest.raises(ValueError, match="unknown sequence layout"):
        open_sequence(tmp_path)


def test_frame_without_depth_is_left_out_by_name_or_refused_when_strict(dvmvs_copy):
    (dvmvs_copy / "depth" / "00003.png").unlink()
    with pytest.warns(UserWarning, match=r"left out 1 of 8 frames that lack a file: 00003 \(no depth\)"):
        seq = open_sequence(dvmvs_copy)
    assert len(seq) == 7 and "00003" not in seq.names and seq[3].name == "00004"  # no index shift
    np.testing.assert_allclose(seq[3].cam_to_world, np.loadtxt(dvmvs_copy / "poses.txt")[4].reshape(4, 4))
    with pytest.raises(FileNotFoundError, match=r"depth/00003.png.*\(strict\)"):
        open_sequence(dvmvs_copy, strict=True)
    for i in range(1, 8):  # one complete frame is not a sequence
        (dvmvs_copy / "depth" / f"{i:05d}.png").unlink(missing_ok=True)
    with pytest.raises(FileNotFoundError, match="only 1 of 8 frames have all of"):
        open_sequence(dvmvs_copy)


def test_pose_count_mismatch(dvmvs_copy):
    poses = np.loadtxt(dvmvs_copy / "poses.txt")
    np.savetxt(dvmvs_copy / "poses.txt", poses[:-1])
    with pytest.raises(ValueError, match="7 poses but .* 8 images"):
        open_sequence(dvmvs_copy)


@pytest.mark.parametrize("corrupt, message", [
    (lambda p: p.__setitem__((2, slice(0, 3), slice(0, 3)), 2 * p[2, :3, :3]), "not rigid"),
    (lambda p: p.__setitem__((2, 3, 0), 0.5), "last row"),
])
def test_bad_poses_name_the_frame(dvmvs_copy, corrupt, message):
    poses = np.loadtxt(dvmvs_copy / "poses.txt").reshape(-1, 4, 4)
    corrupt(poses)
    np.savetxt(dvmvs_copy / "poses.txt", poses.reshape(-1, 16))
    with pytest.raises(ValueError, match=f"frame 00002.*{message}"):
        open_sequence(dvmvs_copy)


def test_bad_intrinsics_shape(dvmvs_copy):
    np.savetxt(dvmvs_copy / "K.txt", np.eye(2))
    with pytest.raises(ValueError, match="K.txt.*3x3"):
        open_sequence(dvmvs_copy)


def test_wrong_image_size_is_named(dvmvs_copy):
    """The odd one out is named when the sequence opens, whichever frame is read first."""
    cv2.imwrite(str(dvmvs_copy / "images" / "00005.png"), np.zeros((50, 60, 3), np.uint8))
    with pytest.raises(ValueError, match=r"1 image\(s\) of another size than the other \d+ "
                                         r"\(128x96, W x H\): .*00005.png is 60x50"):
        open_sequence(dvmvs_copy)
    cv2.imwrite(str(dvmvs_copy / "depth" / "00002.png"), np.zeros((50, 60), np.uint16))
    cv2.imwrite(str(dvmvs_copy / "images" / "00005.png"), np.zeros((96, 128, 3), np.uint8))
    with pytest.raises(ValueError, match=r"1 depth map\(s\) of another size.*00002.png is 60x50"):
        open_sequence(dvmvs_copy)


def test_unreadable_image_is_named(dvmvs_copy):
    (dvmvs_copy / "images" / "00001.png").write_bytes(b"not a png")
    seq = open_sequence(dvmvs_copy)
    with pytest.raises(ValueError, match="cannot decode image file .*00001.png"):
        seq[1]


def test_sample_without_neighbours(synthetic):
    with pytest.raises(ValueError, match="no neighbour"):
        build_sample(synthetic, 2, [])


# --- Silent failures that became messages or correct results ----------------------------------


def test_non_finite_poses_are_skipped_with_a_warning(dvmvs_copy):
    poses = np.loadtxt(dvmvs_copy / "poses.txt").reshape(-1, 4, 4)
    poses[2, 0, 3] = np.nan
    poses[5, 1, 1] = np.inf
    np.savetxt(dvmvs_copy / "poses.txt", poses.reshape(-1, 16))
    with pytest.warns(UserWarning, match="left out 2 frame.*non-finite poses: 00002, 00005"):
        seq = open_sequence(dvmvs_copy)
    assert len(seq) == 6 and "00002" not in seq.names and seq.dropped_frames == ["00002", "00005"]
    assert seq[2].name == "00003"  # frames keep their own names
    np.testing.assert_allclose(seq[2].cam_to_world, poses[3])
    poses[:-1, 0, 3] = np.nan
    np.savetxt(dvmvs_copy / "poses.txt", poses.reshape(-1, 16))
    with pytest.raises(ValueError, match="7 of 8 frames have non-finite poses.*fewer than 2"):
        open_sequence(dvmvs_copy)


def test_7scenes_missing_colour_is_left_out_not_shifted(tmp_path, synthetic):
    root = synthetic.write_7scenes(tmp_path / "seq")
    assert open_sequence(root).names[3] == "frame-000003"
    (root / "frame-000003.color.png").unlink()
    with pytest.warns(UserWarning, match=r"left out 1 of 8 frames.*: 3 \(no colour\)"):
        seq = open_sequence(root)
    assert seq.names[3] == "frame-000004"
    np.testing.assert_allclose(seq[3].cam_to_world, synthetic.cam_to_world[4])
    with pytest.raises(FileNotFoundError, match="frame-000003.color.png"):
        open_sequence(root, strict=True)


def test_7scenes_numbering_gap_is_reported_and_names_are_numbers(tmp_path, synthetic):
    root = synthetic.write_7scenes(tmp_path / "seq")
    for path in root.glob("frame-000004.*"):
        path.unlink()
    with pytest.warns(UserWarning, match="skip 4"):
        seq = open_sequence(root)
    assert len(seq) == 7 and seq[4].name == "frame-000005"
    np.testing.assert_allclose(seq[4].cam_to_world, synthetic.cam_to_world[5])


def test_7scenes_without_intrinsics_file(tmp_path, synthetic):
    root = synthetic.write_7scenes(tmp_path / "seq", intrinsics=False)  # 128x96 images
    with pytest.raises(ValueError, match="not 7-Scenes' 640x480.*--intrinsics FILE"):
        open_sequence(root)
    K = synthetic.K
    seq = open_sequence(root, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    np.testing.assert_allclose(seq[0].K, K)


def test_depth_of_another_size_says_what_to_do(dvmvs_copy, synthetic):
    for path in (dvmvs_copy / "depth").glob("*.png"):
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(path), cv2.resize(raw, (64, 48), interpolation=cv2.INTER_NEAREST))
    seq = open_sequence(dvmvs_copy)
    with pytest.raises(ValueError, match="64x48 but its image 00000.png is 128x96.*'scaled'"):
        seq[0]
    frame = open_sequence(dvmvs_copy, depth_intrinsics="scaled")[0]
    assert frame.depth.shape == (48, 64)
    # The scaled depth camera samples the same scene: resampled to the image, it matches.
    sample = build_sample(open_sequence(dvmvs_copy, depth_intrinsics="scaled"), 0, [1], (96, 128))
    full = build_sample(synthetic, 0, [1], (96, 128))["gt_depth"]
    both = (sample["gt_depth"] > 0) & (full > 0)
    assert np.median(np.abs(sample["gt_depth"][both] - full[both])) < 0.05


def test_scannet_pgm_depth(tmp_path, synthetic):
    root = synthetic.write_scannet(tmp_path / "scannet", depth_suffix=".pgm")
    seq = open_sequence(root)
    assert seq.format == "scannet" and len(seq) == 8 and seq.depth_paths[0].suffix == ".pgm"
    np.testing.assert_allclose(seq[3].depth, synthetic[3].depth, atol=6e-4)


def test_scannet_release_with_more_depth_maps_than_colour_images(tmp_path, synthetic):
    """A release that ships extra depth maps (the authors' demo: 311 depth maps for 301 colour
    images and poses) opens with the complete frames, each under its own number."""
    root = synthetic.write_scannet(tmp_path / "scannet")
    for n in (5, 6):
        (root / "color" / f"{n}.jpg").unlink()
        (root / "pose" / f"{n}.txt").unlink()
    lacking = r"5 \(no colour/pose\), 6 \(no colour/pose\)"
    with pytest.warns(UserWarning, match=rf"left out 2 of 8 frames.*{lacking}"):
        seq = open_sequence(root)
    assert seq.names == ["0", "1", "2", "3", "4", "7"]
    np.testing.assert_allclose(seq[5].cam_to_world, synthetic.cam_to_world[7], atol=1e-6)
    with pytest.raises(FileNotFoundError, match="color/5.jpg"):
        open_sequence(root, strict=True)


def test_depth_in_metres_as_integers_is_detected(dvmvs_copy, synthetic):
    for i in range(len(synthetic)):
        metres = np.round(synthetic[i].depth).astype(np.uint16)
        cv2.imwrite(str(dvmvs_copy / "depth" / f"{i:05d}.png"), metres)
    seq = open_sequence(dvmvs_copy)
    with pytest.raises(ValueError, match=r"largest value is \d, i.e. \d.0 mm.*Metres stored as integers"):
        seq[0]
    assert open_sequence(dvmvs_copy, depth_scale=1)[0].depth.max() >= 1.0


def test_float_depth_written_as_png_says_why(dvmvs_copy, synthetic):
    cv2.imwrite(str(dvmvs_copy / "depth" / "00000.png"), synthetic[0].depth)  # OpenCV: 8-bit
    with pytest.raises(ValueError, match="is 8-bit.*float array to PNG.*uint16"):
        open_sequence(dvmvs_copy)[0]


def test_pose_convention_and_intrinsics_overrides(dvmvs_copy, synthetic):
    poses = np.loadtxt(dvmvs_copy / "poses.txt").reshape(-1, 4, 4)
    np.savetxt(dvmvs_copy / "poses.txt", np.linalg.inv(poses).reshape(-1, 16))
    seq = open_sequence(dvmvs_copy, pose_convention="world_to_cam")
    np.testing.assert_allclose(seq.cam_to_world, poses, atol=1e-9)
    K = np.array([[100.0, 0, 60], [0, 100, 40], [0, 0, 1]])
    np.savetxt(dvmvs_copy / "myK.txt", [100, 100, 60, 40])
    np.testing.assert_allclose(open_sequence(dvmvs_copy, intrinsics=dvmvs_copy / "myK.txt")[0].K, K)
    with pytest.raises(ValueError, match="pose convention"):
        open_sequence(dvmvs_copy, pose_convention="camera_to_world")


def test_keyframe_argument_forms_are_one_syntax_for_every_command():
    from jaxmvd.data.keyframes import parse_keyframes

    assert parse_keyframes("60,120", 200, 2) == [60, 120]
    assert parse_keyframes("152,", 200, 2) == [152]  # one keyframe; "152" would be 152 of them
    assert parse_keyframes("0:12:3", 200, 2) == [2, 5, 8, 11]  # clipped to frames with their views
    assert parse_keyframes("190:200", 200, 2) == parse_keyframes("190:", 200, 2) == list(range(190, 198))
    assert parse_keyframes("::50", 200) == [0, 50, 100, 150]  # every 50th (predict's default is ::5)
    assert parse_keyframes("5", 200, 2) == [2, 51, 100, 148, 197]  # evenly over 2-197
    for bad, message in (("a", "not a count"), ("1:2:3:4", "not a count"), ("0", "count must be"),
                         ("5:10:0", "stride"), ("300,", r"\[300\] outside the sequence's 200"),
                         ("198:", "no keyframe in the range"), (",", "lists no keyframe"), ("-3", "count")):
        with pytest.raises(ValueError, match=message):
            parse_keyframes(bad, 200, 2)


def test_evaluate_intrinsics_argument_forms():
    from experiments.evaluate import _intrinsics

    assert _intrinsics(None) is None and _intrinsics("scaled") == "scaled"
    assert _intrinsics("525,525,320,240") == (525.0, 525.0, 320.0, 240.0)
    assert _intrinsics("K.txt") == Path("K.txt")
    with pytest.raises(SystemExit, match="four numbers"):
        _intrinsics("525,525,320")
