"""Front ends that use the known poses: rotation compensation (exact under pure rotation), depth
turned into flows, the SGM plane sweep and the learned plane sweep on synthetic pairs."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxmvd.data import SyntheticSequence, build_sample
from jaxmvd.pipeline.flow import FLOW_SOURCES, compute_flows, gt_flows, rotation_compensated
from jaxmvd.pipeline.keyframe import triangulate_sample

SIZE = (96, 128)


def _rotated_pair(degrees=(9.0, 4.0)):
    """A synthetic keyframe and a view that only turns (yaw, pitch), no translation."""
    syn = SyntheticSequence(num_frames=2, size=SIZE, seed=1)
    syn.cam_to_world[1] = syn.cam_to_world[0].copy()
    syn.cam_to_world[1][:3, :3] = syn.cam_to_world[0][:3, :3] @ Rotation.from_euler(
        "yx", degrees, degrees=True).as_matrix()
    return build_sample(syn, 0, [1], SIZE)


def test_rotation_compensation_is_exact_under_pure_rotation():
    sample = _rotated_pair()
    reference, ok = (np.asarray(x) for x in gt_flows(sample["gt_depth"], sample["K"], sample["rel_poses"]))
    # A matcher that finds no motion at all: the composed flow is the rotation's own, exactly.
    still = rotation_compensated(lambda s, raft: (np.zeros((1, *SIZE, 2), np.float32),
                                                  np.ones((1, *SIZE), bool)))
    flows, valid = still(sample, None)
    both = valid & ok
    assert both.mean() > 0.7
    np.testing.assert_allclose(flows[both], reference[both], atol=2e-3)
    # With DIS: the warped view matches the keyframe, so the error is a fraction of plain DIS's.
    errors = {}
    for name in ("dis", "dis_rot"):
        f, v = compute_flows(sample, name)
        e = np.linalg.norm(f - reference, axis=-1)[v & ok]
        errors[name] = (np.median(e), np.percentile(e, 95))
    assert errors["dis_rot"][0] < 0.1 and errors["dis_rot"][1] < 0.2 * errors["dis"][1], errors


def test_a_depth_front_end_gives_flows_its_triangulation_reproduces():
    from jaxmvd.studies.matching import depth_to_flows

    syn = SyntheticSequence(num_frames=5, size=SIZE, seed=2, step=0.1)
    sample = build_sample(syn, 2, [0, 4], SIZE)
    flows, valid = depth_to_flows(sample["gt_depth"], sample["K"], sample["rel_poses"])
    tri = triangulate_sample(sample, flows, valid, scale_free=True)
    d, gt = np.asarray(tri.depth), sample["gt_depth"]
    both = (d > 0) & (gt > 0)
    assert both.mean() > 0.8
    np.testing.assert_allclose(d[both], gt[both], rtol=1e-3)
    assert float(np.median(np.asarray(tri.residual)[both])) < 1e-3  # the views agree: no residual


def test_the_sgm_plane_sweep_finds_a_textured_scenes_depth():
    from jaxmvd.studies.matching import SGM, sgm_depth

    syn = SyntheticSequence(num_frames=5, size=(48, 64), seed=3, step=0.1)
    sample = build_sample(syn, 2, [0, 4], (48, 64))
    gt = sample["gt_depth"]
    depth = sgm_depth(sample["images"], sample["K"], sample["rel_poses"], float(np.median(gt[gt > 0])),
                      {**SGM, "planes": 48})
    both = (depth > 0) & (gt > 0)
    assert both.mean() > 0.8
    assert np.median(np.abs(depth[both] - gt[both]) / gt[both]) < 0.1


def test_the_learned_plane_sweep_runs_and_takes_a_training_step():
    pytest.importorskip("optax")
    from jaxmvd.studies.matching import sweepnet_example, sweepnet_source, train_sweepnet

    syn = SyntheticSequence(num_frames=4, size=(64, 96), seed=4, step=0.1)
    examples = [sweepnet_example(build_sample(syn, k, [k + 1], (64, 96))) for k in range(3)]
    params = train_sweepnet(examples, steps=2, batch=2, log=lambda *_: None)
    flows, valid = sweepnet_source(params)(build_sample(syn, 1, [2], (64, 96)))
    assert flows.shape == (1, 64, 96, 2) and np.all(np.isfinite(flows)) and valid.mean() > 0.5
    assert "dis_rot" in FLOW_SOURCES
