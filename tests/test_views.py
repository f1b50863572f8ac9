"""Views chosen from the poses (the `baseline` policy) and the scene depth it is relative to."""

from types import SimpleNamespace

import numpy as np
import pytest

from jaxmvd.data import SyntheticSequence
from jaxmvd.geometry import select_frames
from jaxmvd.geometry.frames import BASELINE_BAND, BASELINE_RATIO
from jaxmvd.pipeline.views import CANDIDATE_RATIOS, choose_ratio, forward_backward_ok, scene_depth

SIZE = (48, 64)


def _line(n, step):
    """n camera-to-world poses along x, `step` apart, looking along z."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = step * np.arange(n)
    return poses


def test_the_baseline_policy_picks_views_by_baseline_over_depth_at_any_frame_rate():
    depth = 2.0
    target = BASELINE_RATIO * depth
    dense = select_frames(_line(400, 0.001), 200, "baseline", num_views=4, scene_depth=depth)  # 1 mm a frame
    assert len(dense) == 4 and 200 not in dense
    for v in dense:
        assert 1 / BASELINE_BAND <= abs(v - 200) * 0.001 / target <= BASELINE_BAND
    assert sorted(dense) == dense and any(v < 200 for v in dense) and any(v > 200 for v in dense)
    fast = select_frames(_line(50, 0.2), 25, "baseline", num_views=4, scene_depth=depth)  # 10x the target
    assert fast == [23, 24, 26, 27]  # none in the band: the two nearest on each side
    # Scale-free: the world and the scene depth scaled alike give the same views.
    assert select_frames(_line(400, 0.0003), 200, "baseline", scene_depth=0.3 * depth) == dense
    at_start = select_frames(_line(400, 0.001), 0, "baseline", num_views=4, scene_depth=depth)
    assert len(at_start) == 4 and all(v > 0 for v in at_start)  # the short side's share goes to the other
    with pytest.raises(ValueError, match="scene depth"):
        select_frames(_line(10, 0.01), 5, "baseline")


def test_the_scene_depth_comes_from_the_images_and_poses_and_scales_with_the_world():
    seq = SyntheticSequence(num_frames=24, size=SIZE, seed=2, step=0.05)
    depth = scene_depth(seq, SIZE, probes=3)
    gt = np.median(np.concatenate([seq[i].depth[seq[i].depth > 0] for i in (6, 12, 18)]))
    assert 0.6 * gt < depth < 1.6 * gt
    np.testing.assert_allclose(scene_depth(seq.rescaled(0.3), SIZE, probes=3), 0.3 * depth, rtol=1e-4)


def test_a_static_camera_has_no_scene_depth_and_says_so():
    seq = SyntheticSequence(num_frames=8, size=SIZE, seed=1, step=0.05)
    seq.cam_to_world = np.repeat(seq.cam_to_world[:1], 8, axis=0)
    with pytest.raises(ValueError, match="one and the same camera position") as err:
        scene_depth(seq, SIZE, probes=2)
    assert "--offsets" not in str(err.value)  # no choice of views can help


def test_commands_keep_catalogue_offsets_and_choose_views_from_the_poses_elsewhere():
    from jaxmvd.cli import _views

    seq = SyntheticSequence(num_frames=24, size=SIZE, seed=2, step=0.05)
    catalogue = SimpleNamespace(policy=None, offsets=None, sequence="embedded")
    assert _views(catalogue, seq, (-2, -1, 1, 2), SIZE) == ("fixed", (-2, -1, 1, 2), None)
    given = SimpleNamespace(policy=None, offsets=[-3, 3], sequence="/somewhere/else")
    assert _views(given, seq, (-2, -1, 1, 2), SIZE) == ("fixed", (-3, 3), None)
    unknown = SimpleNamespace(policy=None, offsets=None, sequence="/somewhere/else",
                              baseline_ratio=BASELINE_RATIO)
    policy, _, depth = _views(unknown, seq, (-2, -1, 1, 2), SIZE)
    assert policy == "baseline" and depth > 0
    auto = SimpleNamespace(policy=None, offsets=None, sequence="/somewhere/else", baseline_ratio="auto",
                           views=4)
    assert _views(auto, seq, (-2, -1, 1, 2), SIZE)[2] == depth
    assert auto.baseline_ratio in CANDIDATE_RATIOS  # resolved to a number for every later use
    fixed = SimpleNamespace(policy=None, offsets=None, sequence="embedded", baseline_ratio="auto", views=4)
    _views(fixed, seq, (-2, -1, 1, 2), SIZE)
    assert fixed.baseline_ratio == BASELINE_RATIO  # (unused with fixed offsets, but a number)


def test_forward_backward_consistency_holds_for_a_shift_and_fails_off_the_view():
    rng = np.random.default_rng(0)
    image = (255 * rng.random((48, 64, 3))).astype(np.float32)
    image = np.stack([np.convolve(image[..., c].ravel(), np.ones(3) / 3, "same").reshape(48, 64)
                      for c in range(3)], -1)  # a little smoother, so that DIS can follow it
    assert forward_backward_ok(image, image).mean() > 0.99  # no motion: flow 0 there and back
    shifted = np.roll(image, 3, axis=1)
    ok = forward_backward_ok(image, shifted)
    assert ok[8:-8, 8:-12].mean() > 0.9  # the interior follows the 3-pixel shift and back
    assert not ok[:, -1:].any()  # the last column lands off the view: not consistent


def test_choose_ratio_picks_the_candidate_with_most_usable_pixels_and_is_scale_free():
    seq = SyntheticSequence(num_frames=60, size=SIZE, seed=3, step=0.01)
    depth = scene_depth(seq, SIZE, probes=3)
    ratio, shares = choose_ratio(seq, depth, SIZE, probes=3)
    assert set(shares) == set(CANDIDATE_RATIOS) and ratio == max(shares, key=shares.get)
    assert all(0.0 <= v <= 1.0 for v in shares.values()) and shares[ratio] > 0.3
    again, shares_scaled = choose_ratio(seq.rescaled(0.2), 0.2 * depth, SIZE, probes=3)
    assert again == ratio
    np.testing.assert_allclose(list(shares_scaled.values()), list(shares.values()), atol=2e-3)


def test_the_baseline_ratio_is_an_option_of_predict_check_and_adapt(tmp_path, capsys, monkeypatch):
    from jaxmvd.cli import build_parser, main
    from jaxmvd.inference.predict import plan_views

    for command in (["check", "seq"], ["predict", "seq", "--checkpoint", "c", "--out", "o"],
                    ["adapt", "seq", "--checkpoint", "c", "--workdir", "w"]):
        assert build_parser().parse_args(command).baseline_ratio == "auto"
        assert build_parser().parse_args(command + ["--baseline-ratio", "0.05"]).baseline_ratio == 0.05
        for bad in ("0", "-0.01", "nan"):
            with pytest.raises(SystemExit):
                build_parser().parse_args(command + ["--baseline-ratio", bad])
    assert "must be finite and > 0" in capsys.readouterr().err
    seq = SyntheticSequence(num_frames=40, size=SIZE, seed=2, step=0.01)
    near = plan_views(seq, [20], "baseline", (), 4, 2.0)[20]
    far = plan_views(seq, [20], "baseline", (), 4, 2.0, ratio=0.06)[20]
    assert max(abs(v - 20) for v in far) > 2 * max(abs(v - 20) for v in near)
    folder = seq.write_dvmvs(tmp_path / "seq")
    monkeypatch.setattr("jaxmvd.pipeline.views.scene_depth", lambda *a, **k: 2.0)  # (tested above)
    assert main(["check", str(folder), "--baseline-ratio", "0.06"]) in (0, 1)
    assert "near 0.06" in capsys.readouterr().out


def test_check_judges_auto_chosen_views_by_their_own_ratio_and_fixed_offsets_by_the_threshold(
        tmp_path, capsys, monkeypatch):
    from jaxmvd.cli import main

    folder = SyntheticSequence(num_frames=40, size=SIZE, seed=2, step=0.005).write_dvmvs(tmp_path / "seq")
    monkeypatch.setattr("jaxmvd.pipeline.views.scene_depth", lambda *a, **k: 2.0)
    monkeypatch.setattr("jaxmvd.pipeline.views.choose_ratio", lambda *a, **k: (0.007, {0.007: 0.9}))
    main(["check", str(folder)])  # views about 3 frames (0.0075 of the depth) away: what auto asked for
    out = capsys.readouterr().out
    assert "near 0.007" in out and "too little parallax" not in out
    main(["check", str(folder), "--offsets", "-1", "1"])  # 0.0025 of the depth, fixed: warned
    assert "below 0.01 of the scene depth, too little parallax" in capsys.readouterr().out
