"""DeMoN's two-view pairs in DPSNet's layout, and DPSNet's protocol: the reader's poses by
reprojection, the metrics on maps with known values, the GT-median anchor, every view a target,
bad input named; and the published anchor on the real SUN3D split where ../shared has it."""

import json

import numpy as np
import pytest
from conftest import shared_sequence

from jaxmvd.data import SyntheticSequence, build_sample, open_sequence, photometric_error
from jaxmvd.data.reprojection import geometric
from jaxmvd.evaluation.benchmark import dpsnet_mask, dpsnet_metrics, evaluate_split, resize_to, score_sample

SIZE = (96, 128)


@pytest.fixture(scope="module")
def synthetic():
    return SyntheticSequence(num_frames=8, size=SIZE, seed=4, step=0.08)


def test_a_pair_written_in_dpsnet_layout_reads_back_with_its_poses(tmp_path, synthetic):
    folder = synthetic.write_demon(tmp_path / "sun3d_test_00000", views=(2, 6))
    seq = open_sequence(folder)
    assert seq.format == "demon" and seq.names == ["0000", "0001"] and seq.has_depth
    np.testing.assert_allclose(seq.cam_to_world, synthetic.cam_to_world[[2, 6]], atol=1e-5)
    np.testing.assert_allclose(seq[1].depth, synthetic[6].depth, rtol=1e-3)  # float16 metres
    # The poses as read explain the images and the depth; read the other way round they do not.
    sample = build_sample(seq, 0, [1], SIZE)
    assert photometric_error(sample) < 0.5 * photometric_error(sample, invert_pose=True)
    rel = np.linalg.inv(seq.cam_to_world[1]) @ seq.cam_to_world[0]
    K = seq[0].K
    assert geometric(seq[0].depth, seq[1].depth, K, rel) < 0.01
    assert geometric(seq[0].depth, seq[1].depth, K, np.linalg.inv(rel)) > 0.05


def test_dpsnet_metrics_on_maps_with_known_values():
    gt = np.array([[1.0, 2.0, 4.0], [0.3, 12.0, np.nan]])  # three pixels outside 0.5-10 m or not finite
    mask = dpsnet_mask(gt)
    np.testing.assert_array_equal(mask, [[True, True, True], [False, False, False]])
    m = dpsnet_metrics(1.1 * gt[mask], gt[mask])
    expected = [0.1, 0.1 * 7 / 3, 0.01 * 7 / 3, 0.1 * np.sqrt(21 / 3), np.log(1.1)]
    np.testing.assert_allclose([m["abs_rel"], m["abs_diff"], m["sq_rel"], m["rmse"], m["rmse_log"]], expected,
                               rtol=1e-9)
    assert m["delta_1.25"] == m["delta_1.25^2"] == m["delta_1.25^3"] == 100.0
    m = dpsnet_metrics(np.array([1.0, 1.5, 3.0]), np.array([1.0, 1.0, 1.0]))  # ratios 1, 1.5, 3
    np.testing.assert_allclose([m["delta_1.25"], m["delta_1.25^2"], m["delta_1.25^3"]],
                               [100 / 3, 200 / 3, 200 / 3])


def test_the_gt_median_anchor_and_the_resize_to_the_gt():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.2, 6.0, (48, 64)).astype(np.float32)
    gt[:5] = 0.0  # invalid
    mask = dpsnet_mask(gt)
    anchor = np.full(gt.shape, np.median(gt[mask]), np.float32)
    scored = score_sample(gt, {"gt_median": anchor, "half": resize_to(np.full((24, 32), 2.0), gt.shape)})
    expected = dpsnet_metrics(np.full(mask.sum(), np.median(gt[mask])), gt[mask])
    for key, value in expected.items():
        assert scored["gt_median"][key] == pytest.approx(value, rel=1e-9)
    assert scored["gt_median"]["coverage"] == 100.0
    assert scored["half"]["abs_diff"] == pytest.approx(np.mean(np.abs(gt[mask] - 2.0)), rel=1e-6)
    # A map with holes keeps a resized pixel only where the four it reads are valid.
    sparse = np.full((24, 32), 3.0, np.float32)
    sparse[10, 10] = 0.0
    up = resize_to(sparse, gt.shape, holes=True)
    assert np.all(up[(up > 0)] == pytest.approx(3.0)) and 0 < (up == 0).sum() <= 16


def test_every_view_is_a_target_once_and_gt_flow_triangulates_exactly(tmp_path, synthetic):
    root = tmp_path / "split"
    names = []
    for i, views in enumerate([(0, 3), (4, 7)]):
        names.append(f"sun3d_test_{i:05d}")
        synthetic.write_demon(root / names[-1], views=views, depth_dtype=np.float32)
    (root / "test_sun3d.txt").write_text("\n".join(names) + "\n")
    from jaxmvd.data.dataset import list_scenes

    scenes = list_scenes(root, "sun3d")
    out = evaluate_split(scenes, size=(48, 64), flow="gt", baseline={"window": 3, "weighting": "uniform"},
                         progress=False, log=lambda *_: None)
    pooled = out["pooled"]
    assert pooled["samples"] == 4 and pooled["gt_median"]["n"] == 4 and "refined" not in pooled
    targets = [(s["target"], s["source"]) for name in names for s in out[name]["samples"]]
    assert targets == [("0000", ["0001"]), ("0001", ["0000"])] * 2
    assert pooled["triangulated"]["n"] == 4 and pooled["triangulated"]["abs_rel"] < 0.03
    json.dumps(out)  # the JSON evaluate.py writes


@pytest.mark.parametrize("damage, message", [
    (lambda f: (f / "0001.jpg").unlink(), r"needs at least two views"),
    (lambda f: (f / "0001.npy").unlink(), r"depth file\(s\) missing: .*0001\.npy"),
    (lambda f: (f / "0000.npy").write_bytes(b"not an array"), r"cannot read depth file .*0000\.npy"),
    (lambda f: np.save(f / "0000.npy", np.zeros((4, 5, 2), np.float32)),
     r"0000\.npy must be a float \[H, W\]"),
    (lambda f: (f / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n1 0 0 0 0 1 0 0 0 0 1\n"),
     r"poses\.txt: each row must hold the 12 numbers"),
    (lambda f: (f / "poses.txt").write_text("2 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0\n"),
     r"poses\.txt row 1 \(view 0000\): pose is not rigid"),
    (lambda f: (f / "poses.txt").write_text("nan 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0\n"),
     r"poses\.txt row 1 \(view 0000\): pose has non-finite entries"),
    (lambda f: (f / "cam.txt").write_text("570 0 320\n0 570 240\n"),
     r"cam\.txt: intrinsics \(a 3x3 K\) must have 9"),
])
def test_a_damaged_pair_folder_is_named(tmp_path, synthetic, damage, message):
    folder = synthetic.write_demon(tmp_path / "pair", views=(0, 2))
    damage(folder)
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        open_sequence(folder, "demon")[0]


def test_the_sun3d_split_gives_the_published_gt_median_anchor():
    """DPSNet's protocol on the real split reproduces the anchor to four decimals (the GT and the
    mask only: no network, no flow)."""
    from jaxmvd.data.dataset import list_scenes

    root = shared_sequence("demon_sun3d")
    samples = []
    for folder in list_scenes(root, "sun3d"):
        seq = open_sequence(folder)
        for k in range(len(seq)):
            gt = seq[k].depth
            mask = dpsnet_mask(gt)
            anchor = np.full(gt.shape, np.median(gt[mask]))
            samples.append(score_sample(gt, {"gt_median": anchor})["gt_median"])
    assert len(samples) == 160
    assert np.mean([s["abs_rel"] for s in samples]) == pytest.approx(0.2323, abs=5e-5)
    assert np.mean([s["delta_1.25"] for s in samples]) == pytest.approx(63.96, abs=5e-3)


def test_a_dataset_of_pairs_trains_with_each_view_a_keyframe_once(tmp_path, synthetic):
    """`dataset:ROOT:sun3d` in a training config: a pair (too short for the fixed offsets) gives
    each view as a keyframe with the other as its view, as the benchmark scores them."""
    from jaxmvd.data.dataset import dataset_ranges
    from jaxmvd.data.keyframes import select_keyframes

    for i, views in enumerate([(0, 3), (4, 7)]):
        synthetic.write_demon(tmp_path / f"sun3d_test_{i:05d}", views=views)
    (tmp_path / "test_sun3d.txt").write_text("sun3d_test_00001\n")
    ranges = dataset_ranges(f"dataset:{tmp_path}:sun3d")
    assert [r.sequence for r in ranges] == [str(tmp_path / "sun3d_test_00001")]
    seq = open_sequence(ranges[0].sequence)
    pairs = select_keyframes(seq.cam_to_world, ranges[0], "fixed", (-2, -1, 1, 2), 4, "pair")
    assert pairs == [(0, [1]), (1, [0])]
