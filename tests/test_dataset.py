"""Datasets of many scenes, `jaxmvd synth`, and the prepared (array_record) training cache."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from jaxmvd.cli import main as cli
from jaxmvd.data.dataset import list_scenes, parse_dataset, parse_sources
from jaxmvd.data.keyframes import FrameRange
from jaxmvd.train.data import DRN_KEYS, gaussian_blur, training_examples, zoomed_crop
from jaxmvd.train.prepare import EXAMPLE_KEYS, PreparedCache, prepare
from jaxmvd.train.settings import settings_from_dict


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    args = ["synth", str(root), "--scenes", "5", "--frames", "8", "--size", "32", "48", "--no-progress"]
    assert cli(args) == 0
    return root


def _data_settings(train: str, **data):
    from experiments.configs import smoke

    c = smoke.get_config().to_dict()
    c["data"].update(train=train, eval="", size=(32, 48), **data)
    return settings_from_dict(c).data


def test_synth_writes_scenes_and_split_lists_that_parse(synth):
    splits = {s: (synth / "splits" / f"{s}.txt").read_text().split() for s in ("train", "val", "test")}
    assert [len(v) for v in splits.values()] == [3, 1, 1]
    assert sorted(sum(splits.values(), [])) == [f"scene{i:04d}_00" for i in range(5)]
    ranges = parse_sources(f"dataset:{synth}:train:2, embedded:0:30:3")
    assert [r.sequence.split("/")[-1] for r in ranges[:3]] == splits["train"]
    assert ranges[0] == FrameRange(str(synth / splits["train"][0]), 0, -1, 2)
    assert ranges[3] == FrameRange("embedded", 0, 30, 3)
    # The same arguments write the same scene.
    again = synth.parent / "again"
    cli(["synth", str(again), "--scenes", "1", "--frames", "8", "--size", "32", "48", "--no-progress"])
    for sub in ("pose/3.txt", "depth/3.png"):
        assert (again / "scene0000_00" / sub).read_bytes() == (synth / "scene0000_00" / sub).read_bytes()


def test_scannet_tree_and_split_files(tmp_path, synth):
    for name in ("scene0000_00", "scene0001_00"):
        shutil.copytree(synth / name, tmp_path / "scans" / name)
    shutil.copytree(synth / "scene0002_00", tmp_path / "scans_test" / "scene0002_00")
    (tmp_path / "scannetv2_train.txt").write_text("scene0001_00\nscene0000_00\nscene9999_00\n")
    with pytest.warns(UserWarning, match="scene9999_00"):
        scenes = list_scenes(tmp_path, "train")
    assert [s.name for s in scenes] == ["scene0001_00", "scene0000_00"]
    with pytest.warns(UserWarning, match="no list for split 'val'"):
        assert len(list_scenes(tmp_path, "val")) == 3
    assert parse_dataset(f"dataset:{tmp_path}:val:4").stride == 4
    assert parse_dataset(f"dataset:{tmp_path}").split is None
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list_scenes(tmp_path / "nowhere")
    # A cache prepared inside the root (`jaxmvd prepare ROOT --out ROOT/cache`) is no scene.
    flat = tmp_path / "flat"
    shutil.copytree(synth / "scene0000_00", flat / "scene0000_00")
    (flat / "cache" / "0123456789abcdef").mkdir(parents=True)
    (flat / "cache" / "0123456789abcdef" / "manifest.json").write_text("{}")
    assert [s.name for s in list_scenes(flat)] == ["scene0000_00"]


def test_prepared_cache_holds_the_training_arrays_and_resumes(tmp_path, synth):
    d = _data_settings(f"dataset:{synth}:train:2")
    # Two processes split the scenes; the second call completes the first's cache.
    first = prepare(d.train, d, tmp_path, progress=False, process_index=0, process_count=2)
    assert first.scenes == 2 and not PreparedCache(first.directory).complete()
    second = prepare(d.train, d, tmp_path, progress=False, process_index=1, process_count=2)
    assert second.directory == first.directory and second.scenes == 3 and second.prepared_now == 1
    again = prepare(d.train, d, tmp_path, progress=False)
    assert again.prepared_now == 0 and again.keyframes == second.keyframes
    cache = PreparedCache(again.directory)
    assert cache.complete()
    expected = training_examples(d.train, d, None, progress=False)
    assert len(cache) == len(expected["image"])
    for i in (0, len(cache) - 1):
        ex = cache[i]
        for key in EXAMPLE_KEYS:
            np.testing.assert_array_equal(ex[key], expected[key][i], err_msg=key)
    manifest = json.loads((cache.directory / "manifest.json").read_text())
    assert manifest["flow"] == "dis_rot" and manifest["size"] == [32, 48]
    # A changed setting writes a new cache beside it, never into it.
    other = prepare(d.train[:1], _data_settings(f"dataset:{synth}:train:2", num_views=2), tmp_path,
                    progress=False)
    assert other.directory != again.directory and len(list(tmp_path.iterdir())) == 2


def test_a_scene_that_fails_is_skipped_with_its_reason_or_stops_a_strict_prepare(tmp_path, synth):
    root = tmp_path / "ds"
    shutil.copytree(synth / "scene0000_00", root / "good")
    (root / "broken" / "color").mkdir(parents=True)
    d = _data_settings(f"dataset:{root}")
    with pytest.raises(ValueError, match="broken"):
        prepare(d.train, d, tmp_path / "strict", progress=False, strict=True)
    with pytest.warns(UserWarning, match="broken skipped"):
        summary = prepare(d.train, d, tmp_path / "cache", progress=False)
    assert (summary.scenes, summary.skipped) == (1, 1)
    skipped = (tmp_path / "cache").glob("*/skipped.0.jsonl")
    assert "broken" in next(skipped).read_text()


def test_prepare_command_writes_the_cache_a_config_would_read(tmp_path, synth, capsys):
    args = ["prepare", str(synth), "--split", "val", "--out", str(tmp_path), "--config", "smoke",
            "--size", "32", "48", "--stride", "2", "--no-progress"]
    assert cli(args) == 0
    assert "1 scene(s) (1 prepared now, 0 skipped)" in capsys.readouterr().out
    d = _data_settings(f"dataset:{synth}:val:2")
    assert prepare(d.train, d, tmp_path, progress=False).prepared_now == 0  # the same cache
    assert cli(["prepare", str(synth), "--out", str(tmp_path), "--process-index", "2",
                "--process-count", "2"]) == 2


def test_grain_batches_equal_the_step_indexed_batches_and_resume_mid_epoch(tmp_path, synth):
    """The grain loader over the cache gives exactly `DRNBatches`' batches (same examples, flips,
    crops, balanced epochs), per process share too, and a loader restored from a saved iterator
    state continues with the batches an uninterrupted one reads."""
    from jaxmvd.train.data import DRNBatches
    from jaxmvd.train.input_pipeline import GrainBatches, cache_groups

    d = _data_settings(f"dataset:{synth}:train:2")
    cache = PreparedCache(prepare(d.train, d, tmp_path, progress=False).directory)
    examples = training_examples(d.train, d, None, progress=False)
    groups = cache_groups(cache)
    np.testing.assert_array_equal(groups, examples["range"])
    steps = 7  # 12 examples, batch 4: three steps an epoch, so resuming at 4 is mid-epoch
    loader = GrainBatches(cache, 4, steps, 3, True, (16, 32), groups, process_index=0, process_count=1)
    reference = DRNBatches(examples, 4, 3, True, groups=groups, crop=(16, 32))
    states = {}
    for step in range(steps):
        batch = loader(step)
        states[step + 1] = loader.get_state()
        expected = reference(step)
        assert set(batch) == set(expected)
        for key in expected:
            np.testing.assert_array_equal(batch[key], expected[key], err_msg=f"step {step} {key}")
    resumed = GrainBatches(cache, 4, steps, 3, True, (16, 32), groups, process_index=0, process_count=1)
    resumed.set_state(states[4], 4)
    for step in range(4, steps):
        np.testing.assert_array_equal(resumed(step)["image"], reference(step)["image"])
    with pytest.raises(ValueError, match="in order"):
        resumed(2)
    # Scale augmentation: the same examples, each in a world scaled by its own s in (0.5, 2).
    scaled = GrainBatches(cache, 4, steps, 3, True, (16, 32), groups, process_index=0, process_count=1,
                          scale=(0.5, 2.0))
    assert "scale=(0.5, 2.0)" in repr(scaled.source)
    for step in range(2):
        x, y = scaled(step), reference(step)
        np.testing.assert_array_equal(x["image"], y["image"])
        s = x["gt_depth"].reshape(4, -1).max(1) / y["gt_depth"].reshape(4, -1).max(1)
        assert np.all((s > 0.5) & (s < 2.0)) and np.ptp(s) > 0
        np.testing.assert_allclose(x["gt_depth"], y["gt_depth"] * s[:, None, None], rtol=1e-6)
        kept = x["tri_depth"] > 0
        np.testing.assert_allclose(x["tri_depth"][kept], (y["tri_depth"] * s[:, None, None, None])[kept],
                                   rtol=1e-6)
        sqrt_h = [b["confidence"][..., 1][kept[..., 0]] for b in (x, y)]
        np.testing.assert_array_equal(*sqrt_h)
    # Photometric augmentation: the same examples, only the image changed, the same way again.
    coloured = [GrainBatches(cache, 4, steps, 3, True, (16, 32), groups, process_index=0, process_count=1,
                             photometric=True) for _ in range(2)]
    assert "photometric=True" in repr(coloured[0].source) and "photometric" not in repr(loader.source)
    for step in range(2):
        x, again, y = coloured[0](step), coloured[1](step), reference(step)
        np.testing.assert_array_equal(x["image"], again["image"])
        for key in set(y) - {"image"}:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)
        assert x["image"].dtype == np.float32 and 0 <= x["image"].min() and x["image"].max() <= 1
        change = np.abs(x["image"] - y["image"]).reshape(4, -1).mean(1)
        assert np.all(change > 1e-3), change  # every example's colours moved
    # Zoom (intrinsics) augmentation: crops of the same size through other focal lengths, the
    # depths resampled, never blended; the same again; at factors (1, 1) the plain crop.
    zoomed = [GrainBatches(cache, 4, steps, 3, True, (16, 32), groups, process_index=0, process_count=1,
                           zoom=(0.8, 1.25)) for _ in range(2)]
    assert "zoom=(0.8, 1.25)" in repr(zoomed[0].source) and "zoom" not in repr(loader.source)
    for step in range(2):
        x, again, y = zoomed[0](step), zoomed[1](step), reference(step)
        for key in y:
            assert x[key].shape == y[key].shape and x[key].dtype == np.float32, key
            np.testing.assert_array_equal(x[key], again[key], err_msg=key)
        assert np.isin(x["gt_depth"], examples["gt_depth"]).all()  # nearest: values of the examples
        assert np.isin(x["tri_depth"], examples["tri_depth"]).all()
        assert not np.array_equal(x["image"], y["image"])
    example = {k: examples[k][0] for k in DRN_KEYS}
    plain = zoomed_crop(example, (3, 5), (16, 32), (1.0, 1.0))
    for key in DRN_KEYS:
        np.testing.assert_allclose(plain[key], example[key][3:19, 5:37], atol=1e-6, err_msg=key)
    closer = zoomed_crop(example, (0, 0), (16, 32), (2.0, 2.0))  # twice the focal length: half the window
    np.testing.assert_array_equal(closer["gt_depth"][::2, ::2], example["gt_depth"][:8, :16])
    norm = np.linalg.norm(closer["normals"], axis=-1)
    assert np.all((np.abs(norm - 1) < 1e-5) | (norm == 0))
    # The blur keeps a flat image flat and its mean, and smooths an edge.
    flat = np.full((6, 7, 3), 0.4)
    np.testing.assert_allclose(gaussian_blur(flat, 0.8), flat, rtol=1e-12)
    edge = np.zeros((6, 8, 3))
    edge[:, 4:] = 1.0
    blurred = gaussian_blur(edge, 0.8)
    assert 0 < blurred[0, 3, 0] < 0.5 < blurred[0, 4, 0] < 1 and gaussian_blur(edge, 0.0) is edge
    # Two processes: each its contiguous half of every global batch.
    for p in (0, 1):
        share = GrainBatches(cache, 4, steps, 3, True, None, None, process_index=p, process_count=2)
        half = DRNBatches(examples, 4, 3, True, p, 2)
        for step in range(3):
            np.testing.assert_array_equal(share(step)["gt_depth"], half(step)["gt_depth"])


def test_evaluate_scores_every_scene_of_a_split_and_pools_them(tmp_path, synth):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "eval.json"
    cmd = [sys.executable, str(root / "experiments" / "evaluate.py"), str(synth), "--split", "train",
           "--size", "32", "48", "--keyframes", "2", "--offsets", "-1", "1", "--flow", "gt",
           "--json", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=root)
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads(out.read_text())
    scenes = (synth / "splits" / "train.txt").read_text().split()
    assert len(summary) == len(scenes) + 1 and "pooled" in summary
    assert all(any(scene in key for key in summary) for scene in scenes)
    per_scene = [v for k, v in summary.items() if k != "pooled"]
    assert len(summary["pooled"]["keyframes"]) == sum(len(v["keyframes"]) for v in per_scene)
    # Per-image metrics averaged over all keyframes: the keyframe-weighted mean of the scenes'.
    weights = [len(v["keyframes"]) for v in per_scene]
    np.testing.assert_allclose(summary["pooled"]["triangulated"]["abs_rel"],
                               np.average([v["triangulated"]["abs_rel"] for v in per_scene], weights=weights),
                               rtol=1e-5)


def test_every_config_makes_settings(synth):
    import importlib
    from pathlib import Path

    folder = Path(__file__).resolve().parents[1] / "experiments" / "configs"
    names = sorted(p.stem for p in folder.glob("*.py") if p.stem != "__init__")
    assert "scannet" in names
    for name in names:
        c = importlib.import_module(f"experiments.configs.{name}").get_config().to_dict()
        c.pop("compare", None), c.pop("transfer", None)  # the studies' own sections
        for key, split in (("train", "train"), ("calibrate", "val")):
            if c["data"].get(key, "").startswith("dataset:"):  # a root that is not here: the synthetic one
                c["data"][key] = f"dataset:{synth}:{split}:10"
        s = settings_from_dict(c)
        assert s.data.train, name


def test_a_killed_prepare_continues_to_the_cache_an_uninterrupted_one_writes(tmp_path, synth):
    import subprocess
    import sys

    code = ("import sys; from tests.test_dataset import _data_settings; "
            "from jaxmvd.train.prepare import prepare; "
            f"d = _data_settings('dataset:{synth}::2'); "
            "prepare(d.train, d, sys.argv[1], progress=False, kill_after=int(sys.argv[2]))")
    root = Path(__file__).resolve().parents[1]
    killed = subprocess.run([sys.executable, "-c", code, str(tmp_path / "a"), "2"], cwd=root,
                            capture_output=True, text=True)
    assert killed.returncode == 3, killed.stderr[-2000:]
    (directory,) = (tmp_path / "a").iterdir()
    assert len(PreparedCache(directory).entries) == 2
    d = _data_settings(f"dataset:{synth}::2")
    resumed = prepare(d.train, d, tmp_path / "a", progress=False)
    assert resumed.prepared_now == 3
    whole = prepare(d.train, d, tmp_path / "b", progress=False)
    assert Path(whole.directory).name == directory.name
    shards = sorted(p.name for p in (directory / "shards").iterdir())
    assert shards == sorted(p.name for p in (Path(whole.directory) / "shards").iterdir())
    assert len(shards) == 5
    for name in shards:
        other = Path(whole.directory) / "shards" / name
        assert (directory / "shards" / name).read_bytes() == other.read_bytes()
