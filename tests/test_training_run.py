"""End-to-end training runs at smoke size: outputs, resumption after a kill, 1 vs 4 devices,
the non-finite guard, and evaluate.py on the trained checkpoint."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments.configs import smoke
from jaxmvd.checkpoint import Checkpointer
from jaxmvd.train import NonFiniteError
from jaxmvd.train.experiment import run_experiment
from jaxmvd.train.logging import read_metrics
from jaxmvd.train.settings import settings_from_dict

ROOT = Path(__file__).resolve().parents[1]


def _settings(**loop):
    c = smoke.get_config().to_dict()
    c["loop"].update(progress=False, **loop)
    return c


def _run(workdir, eval_frames=True, **loop):
    c = _settings(**loop)
    if not eval_frames:  # nor sigma's calibration, which the smoke run's tests check
        c["data"]["eval"] = c["data"]["calibrate"] = ""
    return run_experiment(workdir, settings_from_dict(c))


def _losses(workdir):
    return [r["loss"] for r in read_metrics(Path(workdir) / "metrics.jsonl")]


def _params(workdir):
    ckpt = Checkpointer(Path(workdir) / "checkpoints")
    variables, _ = ckpt.restore_variables()
    ckpt.close()
    return variables


@pytest.fixture(scope="module")
def one_device_run(smoke_run):
    return smoke_run


def test_smoke_run_writes_its_outputs(one_device_run):
    workdir, out = one_device_run
    steps = smoke.get_config().optim.steps
    assert Checkpointer(workdir / "checkpoints").latest_step() == steps
    records = read_metrics(workdir / "metrics.jsonl")
    assert [r["step"] for r in records] == list(range(1, steps + 1))
    assert all(np.isfinite(r["loss"]) for r in records)
    assert list((workdir / "tensorboard" / "drn").glob("events.out.tfevents.*"))
    assert (workdir / "loss_drn.png").is_file() and (workdir / "settings.json").is_file()
    summary = json.loads((workdir / "eval.json").read_text())
    assert summary == json.loads(json.dumps(out))
    (entry,) = summary.values()
    for row in ("triangulated", "baseline", "refined"):
        assert all(np.isfinite(v) for v in entry[row].values())
    assert set(entry["uncertainty"]["rmse_kept"]) == {"100", "95", "90", "80", "70"}
    assert np.isfinite(entry["uncertainty"]["ause"])
    # sigma's post-hoc scale, fitted on the calibration frames, applied to the evaluation's sigma
    calibration = json.loads((workdir / "checkpoints" / "sigma_calibration.json").read_text())
    assert calibration["step"] == steps and calibration["fitted_on"] == ["embedded[30:40]"]
    cal = entry["uncertainty"]["calibration"]
    assert cal["sigma_scale"] == calibration["sigma_scale"] and set(cal["coverage"]) == {"50", "80", "90"}
    assert all(np.isfinite(v) for v in [cal["nll"], cal["raw"]["nll"], *cal["coverage"].values()])


@pytest.mark.slow
def test_four_devices_give_the_one_device_losses(one_device_run, tmp_path):
    assert jax.local_device_count() == 4
    _run(tmp_path, eval_frames=False)  # num_devices=0: every (fake) device, global batch 4
    four, one = _losses(tmp_path), _losses(one_device_run[0])
    # Equal up to float32 reduction order; Adam (lr 1e-3) turns round-off-sized gradient
    # entries into learning-rate-sized steps, so later steps drift apart, by about x5 per step
    # (measured on an AVX2-only CPU: relative differences 5e-6, 1e-4, 1.6e-3, 8e-3, 2.1e-2 at steps
    # 4-8). The first steps are the check; the rest only bounds the drift.
    np.testing.assert_allclose(four[:3], one[:3], rtol=1e-4)
    np.testing.assert_allclose(four, one, rtol=5e-2)


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_result(one_device_run, tmp_path):
    workdir = tmp_path / "w"
    cmd = [sys.executable, str(ROOT / "experiments" / "train.py"), "--config", "smoke",
           "--workdir", str(workdir), "--config.loop.num_devices=1", "--config.loop.progress=False",
           "--config.figures=False", "--config.data.eval=", "--config.data.calibrate="]
    env = dict(os.environ)
    killed = subprocess.run(cmd + ["--config.loop.kill_at_step=5"], capture_output=True, text=True, env=env,
                            timeout=600)
    assert killed.returncode == 3, killed.stdout + killed.stderr
    assert Checkpointer(workdir / "checkpoints").latest_step() == 4
    resumed = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "resumed from step 4" in resumed.stdout
    np.testing.assert_allclose(_losses(workdir), _losses(one_device_run[0]), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(_params(workdir)), jax.tree.leaves(_params(one_device_run[0]))):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_nonfinite_loss_stops_and_keeps_the_last_good_checkpoint(one_device_run, tmp_path):
    with pytest.raises(NonFiniteError, match="step 3"):
        _run(tmp_path, eval_frames=False, num_devices=1, nan_at_step=3)
    ckpt = Checkpointer(tmp_path / "checkpoints")
    assert ckpt.latest_step() == 2
    variables, meta = ckpt.restore_variables()
    assert meta["data_position"] == 2
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(variables))
    np.testing.assert_allclose(_losses(tmp_path), _losses(one_device_run[0])[:2], rtol=1e-6)


def test_a_run_starts_from_another_runs_weights(one_device_run, tmp_path):
    from jaxmvd.train.experiment import initial_drn_variables

    # The source: the smoke run's weights moved by 0.25, saved as a run's checkpoint; the run
    # is otherwise the smoke run (same seed, its compiled programs reused), which without the
    # init would end within a few learning rates of the unmoved weights.
    ckpt = Checkpointer(one_device_run[0] / "checkpoints")
    pretrained, meta = ckpt.restore_variables()
    ckpt.close()
    moved = {**pretrained, "params": jax.tree.map(lambda x: x + 0.25, pretrained["params"])}
    source = tmp_path / "pretrained"
    ckpt = Checkpointer(source / "checkpoints")
    ckpt.save(8, moved, meta)
    ckpt.close()
    c = _settings(num_devices=1)  # the smoke run's (4 devices: test_four_devices_give_the_one_device_losses)
    c["data"]["eval"] = c["data"]["calibrate"] = ""
    c["optim"]["init"] = str(source)
    run_experiment(tmp_path / "w", settings_from_dict(c))
    # Adam moves a weight by at most about the learning rate per step.
    started = _params(tmp_path / "w")
    bound = 1.5 * c["optim"]["steps"] * c["optim"]["learning_rate"]
    for a, b in zip(jax.tree.leaves(started["params"]), jax.tree.leaves(moved["params"])):
        assert np.abs(a - b).max() <= bound
    assert json.loads((tmp_path / "w" / "settings.json").read_text())["optim"]["init"] == str(source)
    # A run that has checkpoints of its own resumes from them, even when the source is gone.
    shutil.rmtree(source / "checkpoints")
    run_experiment(tmp_path / "w", settings_from_dict(c))
    template = jax.tree.map(np.zeros_like, pretrained)
    template["params"] = dict(template["params"])
    template["params"].pop(next(iter(template["params"])))
    ckpt = Checkpointer(source / "checkpoints")
    ckpt.save(8, moved, meta)
    ckpt.close()
    with pytest.raises(ValueError, match="not this run's network"):
        initial_drn_variables(source, template)
    with pytest.raises(FileNotFoundError, match="config.optim.init.*holds no DRN checkpoint"):
        initial_drn_variables(tmp_path / "missing", template)


def test_evaluate_script_writes_finite_json(one_device_run, tmp_path):
    workdir, _ = one_device_run
    out = tmp_path / "eval.json"
    run = subprocess.run([sys.executable, str(ROOT / "experiments" / "evaluate.py"),
                          "--checkpoint", str(workdir), "embedded", "--keyframes", "60,120",
                          "--size", "64", "96", "--json", str(out), "--out", str(tmp_path / "figures")],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads(out.read_text())
    entry = summary["embedded"]
    assert entry["keyframes"] == [60, 120]
    for row in ("triangulated", "baseline", "refined"):
        assert all(np.isfinite(v) for v in entry[row].values()), row
    u = entry["uncertainty"]
    assert all(np.isfinite(v) for v in [*u["rmse_kept"].values(), *u["oracle_kept"].values(), u["ause"]])
    assert (tmp_path / "figures" / "panel_embedded.png").is_file()
    scale = json.loads((workdir / "checkpoints" / "sigma_calibration.json").read_text())["sigma_scale"]
    assert u["calibration"]["sigma_scale"] == scale and f"sigma scale {scale:.3f}" in run.stdout


@pytest.mark.slow
def test_evaluate_ensemble_of_a_checkpoint_with_itself_equals_the_checkpoint(one_device_run, tmp_path,
                                                                              monkeypatch):
    """`--checkpoint A --checkpoint A`: the deep-ensemble path (mean depth, mixture variance;
    metric log-scale from a relative-error model) reproduces A's own rows and uncertainty."""
    from experiments import evaluate

    workdir, _ = one_device_run

    def evaluate_with(members: int, name: str) -> dict:
        out = tmp_path / f"{name}.json"
        argv = ["evaluate.py", *["--checkpoint", str(workdir)] * members, "embedded", "--keyframes", "60",
                "--size", "64", "96", "--json", str(out), "--out", str(tmp_path / name)]
        monkeypatch.setattr(sys, "argv", argv)
        evaluate.main()
        return json.loads(out.read_text())["embedded"]

    single, ensemble = evaluate_with(1, "single"), evaluate_with(2, "ensemble")
    for metric, value in single["refined"].items():
        assert ensemble["refined"][metric] == pytest.approx(value, rel=1e-5, abs=1e-6), metric
    for key in ("rmse_kept", "oracle_kept"):
        for kept, value in single["uncertainty"][key].items():
            assert ensemble["uncertainty"][key][kept] == pytest.approx(value, rel=1e-4), (key, kept)


@pytest.mark.slow
def test_flow_and_joint_stages_train_raft_with_the_drn(tmp_path):
    """RAFT trained here (synthetic GT flow, then l_o on the posed frames) feeds the DRN; the
    joint stage then fine-tunes both, and load_trained returns the jointly tuned pair."""
    from jaxmvd.inference.load import load_trained

    c = _settings(num_devices=1)
    c["data"].update(flow="raft", eval="", calibrate="")
    c["optim"]["steps"] = 2
    c["flow"] = dict(enabled=True, variant="small", synthetic_steps=1, synthetic_scenes=1, real_steps=1,
                     batch_size=2, iters=2, eval_iters=2)
    c["joint"] = dict(enabled=True, steps=2, batch_size=2, iters=2)
    run_experiment(tmp_path, settings_from_dict(c))
    for name in ("checkpoints_flow_synthetic", "checkpoints_flow", "checkpoints", "checkpoints_joint"):
        assert Checkpointer(tmp_path / name).latest_step() is not None, name
    records = read_metrics(tmp_path / "metrics.jsonl")
    assert {r["stage"] for r in records} == {"flow_synthetic", "flow", "drn", "joint"}
    joint = [r for r in records if r["stage"] == "joint"]
    assert [r["step"] for r in joint] == [1, 2]
    assert all(r["loss"] == pytest.approx(r["drn_loss"] + r["flow_loss"], rel=1e-5) for r in joint)
    meta = Checkpointer(tmp_path / "checkpoints").restore_meta()
    assert meta["data"]["raft"]["from_checkpoint"] and meta["data"]["flow"] == "raft"

    _, drn_variables, meta, raft = load_trained(tmp_path)
    assert meta["joint"]["steps"] == 2
    flow_variables, _ = Checkpointer(tmp_path / "checkpoints_flow").restore_variables()
    drn_separate = _params(tmp_path)
    for before, after in ((flow_variables, raft.variables), (drn_separate, drn_variables)):
        moved = jax.tree.map(lambda x, y: float(np.abs(x - y).max()), before["params"], after["params"])
        assert max(jax.tree.leaves(moved)) > 0


@pytest.mark.slow
def test_normal_net_stage_feeds_the_drn(tmp_path):
    """config.data.normals="network": the normals stage trains the normal net (checkpointed),
    the DRN trains on its normals, the held-out evaluation uses it, and the checkpoint loads it back."""
    from jaxmvd.inference.load import load_members, load_normal_network

    c = _settings(num_devices=1)
    c["data"].update(normals="network", eval="embedded:40:46:2")
    c["optim"]["steps"] = 2
    c["normal_net"] = dict(steps=2, batch_size=2)
    c["figures"] = False
    out = run_experiment(tmp_path, settings_from_dict(c))
    assert Checkpointer(tmp_path / "checkpoints_normals").latest_step() == 2
    assert {r["stage"] for r in read_metrics(tmp_path / "metrics.jsonl")} == {"normals", "drn"}
    meta = Checkpointer(tmp_path / "checkpoints").restore_meta()
    assert meta["data"]["normal_net"]["weights"] == "checkpoints_normals"  # relative to WORKDIR
    # A copied WORKDIR loads on its own: the original is gone.
    copy = tmp_path.parent / f"{tmp_path.name}_copy"
    shutil.copytree(tmp_path, copy)
    shutil.rmtree(tmp_path / "checkpoints_normals")
    (member,) = load_members([copy])
    model, variables = member.normal_network
    assert member.normal_source == "network"
    image = np.zeros((1, 64, 96, 3), np.float32)
    normals = np.asarray(jax.jit(model.apply)(variables, image))
    assert np.allclose(np.linalg.norm(normals, axis=-1), 1, atol=1e-4)
    with pytest.raises(FileNotFoundError):
        load_normal_network(meta, tmp_path)
    (row,) = out.values()
    assert all(np.isfinite(v) for v in row["refined"].values())


@pytest.mark.parametrize("section, key", [("model", "depth_scale"), ("data", "balance")])
def test_config_rejects_unknown_choices(section, key):
    """A misspelt choice in a config fails when the settings are built, naming the entry."""
    c = smoke.get_config().to_dict()
    c[section][key] = "mean"
    with pytest.raises(ValueError, match=f"config.{section}.{key}"):
        settings_from_dict(c)


def test_config_rejects_a_scale_loss_without_a_per_keyframe_scale():
    """optim.scale_loss_weight supervises median_global's head: other depth scales reject it."""
    c = smoke.get_config().to_dict()
    c["optim"]["scale_loss_weight"] = 1.0
    with pytest.raises(ValueError, match="config.optim.scale_loss_weight"):
        settings_from_dict(c)
    c["model"]["depth_scale"] = "median_global"
    assert settings_from_dict(c).optim.scale_loss_weight == 1.0


@pytest.mark.slow
def test_a_synthetic_dataset_prepares_trains_and_evaluates_per_scene(tmp_path):
    """A dataset of 6 scenes with split lists: `jaxmvd synth`, `jaxmvd prepare` of the train
    split, 4 training steps that read that cache (nothing prepared again), then evaluate.py on
    the test split: one row per scene."""
    from jaxmvd.cli import main as cli

    root = tmp_path / "synth"
    assert cli(["synth", str(root), "--scenes", "6", "--frames", "10", "--size", "64", "96",
                "--no-progress"]) == 0
    assert cli(["prepare", str(root), "--split", "train", "--out", str(tmp_path / "cache"),
                "--config", "smoke", "--no-progress"]) == 0
    workdir = tmp_path / "w"
    train = subprocess.run([sys.executable, str(ROOT / "experiments" / "train.py"), "--config", "smoke",
                            "--workdir", str(workdir), f"--config.data.train=dataset:{root}:train",
                            "--config.data.eval=", "--config.data.calibrate=", "--config.optim.steps=4",
                            "--config.loop.num_devices=1",
                            "--config.loop.progress=False", f"--config.data.prepared={tmp_path / 'cache'}"],
                           capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert train.returncode == 0, train.stderr[-3000:]
    assert "of 4 range(s)" in train.stdout and "prepared now" not in train.stdout  # the CLI's cache
    assert len(read_metrics(workdir / "metrics.jsonl")) == 4
    out = tmp_path / "test.json"
    evaluate = subprocess.run([sys.executable, str(ROOT / "experiments" / "evaluate.py"), "--checkpoint",
                               str(workdir), str(root), "--split", "test", "--keyframes", "3",
                               "--json", str(out), "--out", str(tmp_path / "figures")],
                              capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert evaluate.returncode == 0, evaluate.stderr[-3000:]
    summary = json.loads(out.read_text())
    (test_scene,) = (root / "splits" / "test.txt").read_text().split()
    (key,) = summary
    assert test_scene in key and np.isfinite(summary[key]["refined"]["rmse"])


def test_the_scenes_recipe_trains_pairs_and_four_view_keyframes_in_one_batch(tmp_path):
    """A tiny `scenes` run: two DeMoN pairs (one view per keyframe) beside frames of the embedded
    sample (four views) through the prepared cache, in one batch shape."""
    from experiments.configs import scenes
    from jaxmvd.data import SyntheticSequence
    from jaxmvd.train.prepare import PreparedCache

    syn = SyntheticSequence(num_frames=6, size=(96, 128), seed=5, step=0.1)
    for i, views in enumerate([(0, 2), (3, 5)]):
        syn.write_demon(tmp_path / "pairs" / f"sun3d_test_{i:05d}", views=views)
    (tmp_path / "train.txt").write_text("sun3d_test_00000\nsun3d_test_00001\n")
    c = scenes.get_config().to_dict()
    tiny = smoke.get_config().to_dict()
    c.update(model=tiny["model"], fast_compile=True, baseline_windows=tiny["baseline_windows"])
    c["data"].update(size=(64, 96), train_crop=(), eval="", calibrate="",
                     sources={"sun3d": f"dataset:{tmp_path / 'pairs'}:{tmp_path / 'train.txt'}",
                              "hololens": "embedded:0:12:3", "redkitchen": ""})
    c["optim"].update(steps=3, warmup_steps=1)
    c["loop"].update(progress=False, num_devices=1, checkpoint_every=3)
    run_experiment(tmp_path / "run", settings_from_dict(c))
    assert len(read_metrics(tmp_path / "run" / "metrics.jsonl")) == 3
    (cache,) = [p for p in (tmp_path / "run" / "cache" / "prepared").iterdir() if p.is_dir()]
    views = [np.asarray(PreparedCache(cache)[i]["views"]) for i in range(len(PreparedCache(cache)))]
    counts = sorted({int((v >= 0).sum()) for v in views})
    assert counts == [1, 4] and len({v.shape for v in views}) == 1, counts
