"""TSDF fusion in JAX: the same volume and mesh as Open3D's UniformTSDFVolume (skipped without
it), sigma weighting, scale, the memory bound, and the mesh metrics."""

import numpy as np
import pytest

from jaxmvd.data import SyntheticSequence
from jaxmvd.fusion import VolumeSpec, extract_mesh, fuse, mesh_metrics, pixel_weights, volume_spec


@pytest.fixture(scope="module")
def frames():
    syn = SyntheticSequence(num_frames=6, size=(48, 64), seed=3)
    frames = [syn[i] for i in range(6)]
    return (np.stack([f.depth for f in frames]), syn.K, np.stack([f.cam_to_world for f in frames]),
            np.stack([f.image for f in frames]))


def _cube(poses, length=4.0, res=48, trunc=0.25):
    origin = poses[0][:3, 3] + 2.0 * poses[0][:3, 2] - length / 2  # a cube 2 m in front of the first camera
    return VolumeSpec(tuple(float(x) for x in origin), length / res, (res, res, res), trunc)


def test_the_tsdf_and_mesh_equal_open3d_uniform_tsdf_volume(frames):
    o3d = pytest.importorskip("open3d")
    depths, K, poses, images = frames
    spec = _cube(poses)
    volume, _ = fuse(depths, K, poses, pixel_weights(depths, mode="uniform"), images, spec)
    res, length = spec.shape[0], spec.shape[0] * spec.voxel
    ref = o3d.pipelines.integration.UniformTSDFVolume(
        length=length, resolution=res, sdf_trunc=spec.trunc,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
        origin=np.asarray(spec.origin, np.float64).reshape(3, 1))
    height, width = depths.shape[1:]
    intrinsic = o3d.camera.PinholeCameraIntrinsic(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    for depth, image, pose in zip(depths, images, poses):
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(image)), o3d.geometry.Image(depth.astype(np.float32)),
            depth_scale=1.0, depth_trunc=1e6, convert_rgb_to_intensity=False)
        ref.integrate(rgbd, intrinsic, np.linalg.inv(pose))
    tsdf_weight = np.asarray(ref.extract_volume_tsdf()).reshape(res, res, res, 2)
    np.testing.assert_array_equal(volume["weight"], tsdf_weight[..., 1])
    seen = volume["weight"] > 0
    assert 0.05 < seen.mean() < 0.95
    np.testing.assert_allclose(volume["tsdf"][seen], tsdf_weight[..., 0][seen], atol=1e-4)
    colour = np.asarray(ref.extract_volume_color()).reshape(res, res, res, 3)
    np.testing.assert_allclose(volume["colour"][seen], colour[seen], atol=1e-3)
    vertices, faces, _ = extract_mesh(volume, spec)
    mesh = ref.extract_triangle_mesh()
    theirs = np.asarray(mesh.vertices)
    assert len(faces) == len(mesh.triangles) and len(vertices) == len(theirs) > 500
    from scipy.spatial import cKDTree

    assert cKDTree(theirs).query(vertices)[0].max() < 1e-4  # the same vertices
    metrics = mesh_metrics((vertices, faces), (theirs, np.asarray(mesh.triangles)), count=20_000)
    assert metrics["f_score"] > 99.9 and metrics["chamfer"] < 0.2 * spec.voxel  # (the sampling's spacing)


def _plane_views(z=2.0, size=(48, 64), n=4):
    """Depth maps of the plane z = `z` (world) seen from n cameras along x, looking along +z."""
    h, w = size
    K = np.array([[60.0, 0, (w - 1) / 2], [0, 60.0, (h - 1) / 2], [0, 0, 1]])
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.linspace(-0.2, 0.2, n)
    return np.full((n, h, w), z, np.float32), K, poses


def _mesh_z(depths, K, poses, weights, spec):
    volume, _ = fuse(depths, K, poses, weights, spec=spec)
    vertices, _, _ = extract_mesh(volume, spec)
    return float(np.median(vertices[:, 2]))


def test_sigma_weights_follow_the_sure_depth_and_uniform_weights_average():
    depths, K, poses = _plane_views()
    wrong = depths.copy()
    wrong[1::2] += 0.1  # every other view 10 cm too far, and unsure of it
    sigma = np.where(wrong > 2.05, 0.5, 0.01).astype(np.float32)
    spec = volume_spec(wrong, K, poses, voxel=0.02, trunc=0.2)
    uniform = _mesh_z(wrong, K, poses, pixel_weights(wrong, sigma, "uniform"), spec)
    weighted = _mesh_z(wrong, K, poses, pixel_weights(wrong, sigma, "sigma"), spec)
    cut = _mesh_z(wrong, K, poses, pixel_weights(wrong, sigma, "uniform", max_sigma=0.1), spec)
    assert abs(uniform - 2.05) < 0.01
    assert abs(weighted - 2.0) < 0.005 and abs(cut - 2.0) < 0.005
    unknown = pixel_weights(wrong, sigma, "sigma", unknown=np.array([True, False, False, False]))
    assert not unknown[0].any() and unknown[1:].all()


def test_the_default_volume_scales_with_the_world(frames):
    depths, K, poses, images = frames
    weights = pixel_weights(depths, mode="uniform")
    meshes = []
    for s in (1.0, 0.2):
        scaled = poses.copy()
        scaled[:, :3, 3] *= s
        volume, spec = fuse(depths * s, K, scaled, weights, images)
        meshes.append((extract_mesh(volume, spec)[0], spec))
    (a, spec_a), (b, spec_b) = meshes
    assert spec_a.shape == spec_b.shape and spec_b.voxel == pytest.approx(0.2 * spec_a.voxel, rel=1e-6)
    # The same surface, s times: float32 round-off moves a vertex or two across a cube's corner.
    from scipy.spatial import cKDTree

    assert len(a) > 1000 and abs(len(a) - len(b)) <= 1e-3 * len(a)
    gaps = cKDTree(0.2 * a).query(b)[0]
    assert np.median(gaps) < 1e-4 * spec_b.voxel and np.quantile(gaps, 0.999) < 0.01 * spec_b.voxel


def test_a_volume_too_large_for_memory_says_what_voxel_would_fit(frames):
    depths, K, poses, _ = frames
    with pytest.raises(ValueError, match=r"needs .* GiB, more than the 0\.0 GiB allowed: use --voxel"):
        volume_spec(depths, K, poses, voxel=0.005, max_bytes=2**20)
    fits = volume_spec(depths, K, poses, max_bytes=2**30)
    assert fits.num_voxels > 0
    with pytest.raises(ValueError, match="no keyframe has a valid depth"):
        volume_spec(np.zeros_like(depths), K, poses)


def test_mesh_metrics_of_a_mesh_against_itself_and_a_shifted_copy():
    depths, K, poses = _plane_views()
    volume, spec = fuse(depths, K, poses, pixel_weights(depths, mode="uniform"), voxel=0.02)
    vertices, faces, _ = extract_mesh(volume, spec)
    same = mesh_metrics((vertices, faces), (vertices, faces), count=20_000)
    assert same["f_score"] > 99 and same["chamfer"] < 0.01
    far = mesh_metrics((vertices + [0, 0, 0.1], faces), (vertices, faces), count=20_000)
    assert far["precision"] < 1 and far["recall"] < 1 and far["accuracy"] == pytest.approx(0.1, abs=0.01)
    # The protocol's cap: a copy 3 m away scores 1 m, not 3 m.
    gone = mesh_metrics((vertices + [0, 0, 3.0], faces), (vertices, faces), count=5_000)
    assert gone["accuracy"] == gone["completeness"] == 1.0
    assert mesh_metrics((vertices + [0, 0, 3.0], faces), (vertices, faces), count=5_000,
                        max_distance=None)["accuracy"] == pytest.approx(3.0, abs=0.01)


def test_predicted_surface_where_the_reference_never_looked_is_left_out_of_accuracy_only():
    from jaxmvd.fusion import observed_points

    depths, K, poses = _plane_views()
    holed = depths.copy()
    holed[:, :, :32] = 0  # the reference's depth has a hole over the left half of every view
    spec = volume_spec(depths, K, poses, voxel=0.02)
    ref_volume, _ = fuse(holed, K, poses, pixel_weights(holed, mode="uniform"), spec=spec)
    ref = extract_mesh(ref_volume, spec)[:2]
    full = fuse(depths, K, poses, pixel_weights(depths, mode="uniform"), spec=spec)[0]
    whole = extract_mesh(full, spec)[:2]
    # The predicted plane is right everywhere: only the part the reference saw may be scored.
    seen = observed_points(whole[0], ref_volume["weight"], spec)
    assert 0.2 < seen.mean() < 0.8
    assert not observed_points(np.array([[1e3, 0.0, 0.0]]), ref_volume["weight"], spec).any()
    culled = mesh_metrics(whole, ref, count=20_000, observed=(ref_volume["weight"], spec))
    plain = mesh_metrics(whole, ref, count=20_000, max_distance=None)
    assert culled["precision"] > 97 and plain["precision"] < 80  # the hole's true surface is not an error
    assert culled["recall"] == pytest.approx(plain["recall"])  # completeness uses every predicted point
    # A wrong surface in space the reference saw as free still counts.
    wrong = mesh_metrics((whole[0] - [0, 0, 0.3], whole[1]), ref, count=20_000,
                         observed=(ref_volume["weight"], spec))
    assert wrong["precision"] < 5


def test_fuse_predicts_then_writes_a_coloured_mesh_where_the_depth_is(smoke_run, tmp_path, capsys):
    import json

    from jaxmvd.cli import main
    from jaxmvd.fusion.mesh import read_mesh

    workdir, _ = smoke_run
    out = tmp_path / "out"
    assert main(["fuse", "embedded", "--checkpoint", str(workdir), "--out", str(out), "--keyframes",
                 "150,160,170", "--no-progress", "--no-panels", "--no-check"]) == 0
    assert "mesh: " in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    mesh = summary["mesh"]
    vertices, faces = read_mesh(out / "mesh.ply")
    assert mesh["faces"] == len(faces) > 100 and mesh["weights"] == "sigma" and mesh["keyframes"] == 3
    # The surface lies among the predicted points (the same keyframes' back-projected depth).
    from plyfile import PlyData
    from scipy.spatial import cKDTree

    cloud = PlyData.read(str(out / "points.ply"))["vertex"]
    points = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=-1)
    assert np.median(cKDTree(points).query(vertices)[0]) < 2 * mesh["voxel"]


def test_the_rerun_recording_holds_cameras_images_depth_sigma_points_and_mesh(smoke_run, tmp_path):
    rr = pytest.importorskip("rerun")
    if not hasattr(rr, "chunk"):
        pytest.skip("this rerun-sdk has no RrdReader (rerun.chunk) to read a recording back")
    from jaxmvd.cli import main

    workdir, _ = smoke_run
    out, rrd = tmp_path / "out", tmp_path / "scan.rrd"
    assert main(["fuse", "embedded", "--checkpoint", str(workdir), "--out", str(out), "--keyframes",
                 "150,160", "--no-progress", "--no-panels", "--no-check", "--rerun", str(rrd)]) == 0
    store = rr.chunk.RrdReader(str(rrd)).store()
    paths = set(store.schema().entity_paths())
    for entity in ("/world/camera", "/world/camera/image", "/world/camera/depth", "/world/camera/sigma",
                   "/world/points", "/world/mesh"):
        assert entity in paths, (entity, paths)
    rows = {}
    for chunk in store.stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/world/camera/image"] == rows["/world/camera/depth"] == 2  # one per keyframe
    assert rows["/world/mesh"] == 1 and rows["/world/points"] == 1


def test_evaluate_mesh_scores_each_row_against_the_gt_mesh_in_the_json(tmp_path, capsys):
    import json

    from jaxmvd.cli import main

    folder = SyntheticSequence(num_frames=12, size=(64, 96), seed=4, step=0.08).write_dvmvs(tmp_path / "seq")
    out = tmp_path / "eval.json"
    assert main(["evaluate", str(folder), "--offsets", "-2", "-1", "1", "2", "--size", "64", "96",
                 "--keyframes", "4", "--mesh", "--json", str(out), "--out", str(tmp_path / "figs"),
                 "--save-maps", str(tmp_path / "maps")]) == 0
    maps = np.load(tmp_path / "maps" / "seq.npz")  # no checkpoint: no refined depth or sigma
    assert set(maps.files) == {"keyframes", "image", "gt", "tri", "K", "cam_to_world"}
    assert maps["tri"].shape == maps["gt"].shape == (4, 64, 96) and maps["K"].shape == (4, 3, 3)
    assert "| triangulated |" in capsys.readouterr().out
    entry = json.loads(out.read_text())["seq"]
    assert set(entry["mesh"]) == {"triangulated", "baseline"}  # no checkpoint: no refined rows
    for row in entry["mesh"].values():
        assert set(row) == {"accuracy", "completeness", "chamfer", "precision", "recall", "f_score"}
        assert 0 < row["f_score"] <= 100 and row["chamfer"] < 0.5
    assert entry["mesh_reference"]["faces"] > 0 and 0 < entry["mesh_reference"]["observed"] <= 1
    assert set(entry["mesh_whole"]) == set(entry["mesh"])
    assert "mesh_sigma_thresholds" not in entry  # (no refined rows, no sigma volume)


def test_mesh_table_scores_the_sigma_volume_at_each_meshing_threshold():
    from types import SimpleNamespace

    from jaxmvd.evaluation.meshes import MESH_ROWS, mesh_table

    syn = SyntheticSequence(num_frames=6, size=(48, 64), seed=3)
    keyframes = [1, 3, 5]
    gt = np.stack([syn[k].depth for k in keyframes]).astype(np.float32)
    rng = np.random.default_rng(0)
    noisy = gt * (1 + 0.02 * rng.standard_normal(gt.shape)).astype(np.float32)
    sigma = np.where(rng.random(gt.shape) < 0.5, 0.01, 0.2).astype(np.float32) * gt
    res = SimpleNamespace(name="syn", keyframes=keyframes, gt_depth=gt, tri_depth=noisy, baseline=noisy,
                          depth=noisy[:, None], sigma=sigma,
                          image=np.stack([syn[k].image for k in keyframes]) / 255.0)
    entries = mesh_table(res, syn, (48, 64), count=5_000, thresholds=(0.1, 1.0))
    assert tuple(entries["mesh"]) == MESH_ROWS
    sweep = entries["mesh_sigma_thresholds"]
    assert set(sweep) == {"0.1", "1"}
    assert sweep["1"]["protocol"] == entries["mesh"]["refined_sigma"]  # the row is threshold 1
    assert sweep["1"]["whole"] == entries["mesh_whole"]["refined_sigma"]


def _maps(tmp_path, bad_share=0.3):
    """A maps file as evaluate.py --save-maps writes it: GT with 1 % noise, a share of pixels 25 %
    too far, and a sigma that ranks them only by chance."""
    from jaxmvd.evaluation.refined import KeyframeResults, save_maps

    syn = SyntheticSequence(num_frames=8, size=(48, 64), seed=3)
    keyframes = [1, 3, 5, 7]
    gt = np.stack([syn[k].depth for k in keyframes]).astype(np.float32)
    rng = np.random.default_rng(0)
    bad = rng.random(gt.shape) < bad_share
    depth = (gt * (1 + 0.01 * rng.standard_normal(gt.shape)) * np.where(bad, 1.25, 1.0)).astype(np.float32)
    sigma = (0.05 * gt * rng.uniform(0.5, 2, gt.shape)).astype(np.float32)
    none = np.zeros_like(gt)
    res = KeyframeResults("syn", keyframes, [[]] * 4, np.stack([syn[k].image for k in keyframes]) / 255.0, gt,
                          depth, none, none, depth, depth=depth[:, None], sigma=sigma)
    path = tmp_path / "syn.npz"
    save_maps(res, path, np.stack([syn.K] * 4), np.stack([syn.cam_to_world[k] for k in keyframes]))
    return path


def test_fusion_weights_study_oracle_beats_uniform_and_consistency_counts_agreeing_keyframes(tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import fusion_weights

    path = _maps(tmp_path)
    m = np.load(path)
    exact = fusion_weights.consistent_views(m["gt"], m["K"], m["cam_to_world"], 0.01)
    assert (exact >= 1).mean() > 0.9  # exact depth agrees with the other keyframes wherever they see it
    one_off = m["gt"] * np.array([1.25, 1, 1, 1], np.float32)[:, None, None]  # keyframe 0 is 25 % too far
    counts = fusion_weights.consistent_views(one_off, m["K"], m["cam_to_world"], 0.05)
    assert (counts[0] >= 1).mean() < 0.05 and (counts[1:] >= 1).mean() > 0.9
    assert counts[1:].max() <= 2  # keyframe 0 agrees with none of them
    res = fusion_weights.study(path)
    mesh = res["mesh"]
    assert mesh["oracle 1/err²"]["f_score"] > mesh["uniform"]["f_score"] + 5
    # sigma was drawn independently of the error (over depth it is even lower where depth is too far)
    assert res["spearman_sigma_error"] < 0.1
    assert "| uniform |" in fusion_weights.table({str(path): res, str(tmp_path / "b" / "syn.npz"): res})
