"""A whole training run: data -> DRN training -> held-out evaluation, with its outputs.

`run_experiment(workdir, settings)` is what `python experiments/train.py` calls with the
settings made from its config. WORKDIR then holds:

| path                        | what                                                              |
| --------------------------- | ----------------------------------------------------------------- |
| `checkpoints/`              | orbax CheckpointManager of the DRN train state (one folder per step) |
| `settings.json`             | the run's settings (`train.py` also writes `config.json`)          |
| `metrics.jsonl`             | one JSON object per step: step, stage, loss, grad_norm, L_k, time |
| `tensorboard/`              | TensorBoard events                                                |
| `loss_drn.png`              | the loss curve                                                    |
| `checkpoints_flow*/`        | the flow stage's RAFT (when config.flow is on)                    |
| `checkpoints_normals/`      | the normal net (when config.data.normals is "network")            |
| `checkpoints_joint/`        | the joint stage's RAFT and DRN (when config.joint is on)           |
| `eval.json`, `eval.md`      | held-out evaluation (`evaluate.py --json` schema) and its tables |
| `eval_before_joint.*`       | the same of the separately trained stages (joint runs)            |
| `panel_*.png`, `sparsification.png` | the paper-style panel per sequence and the sparsification curves |
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxmvd.checkpoint import (
    Checkpointer,
    drn_model,
    joint_variables,
    portable_path,
    split_variables,
    write_calibration,
)
from jaxmvd.evaluation.refined import evaluate_ranges, fit_calibration, format_tables, json_summary
from jaxmvd.evaluation.report import refinement_panel, sparsification_plot
from jaxmvd.inference.load import load_trained
from jaxmvd.inference.outputs import write_json
from jaxmvd.models import DRN, init_variables
from jaxmvd.pipeline import choose_baseline, make_refiner, post_settings
from jaxmvd.train.data import Batches
from jaxmvd.train.drn import drn_loss_fn
from jaxmvd.train.flow_stage import flow_checkpoint, posed_keyframes, train_flow
from jaxmvd.train.input_pipeline import GrainBatches, cache_groups
from jaxmvd.train.joint import joint_loss_fn, joint_optimizer
from jaxmvd.train.loop import fit
from jaxmvd.train.normals import STAGE as NORMAL_STAGE
from jaxmvd.train.normals import train_normal_stage
from jaxmvd.train.prepare import prepared_cache
from jaxmvd.train.settings import DataSettings, OptimSettings, RunSettings, apply_compile_settings


def make_optimizer(o: OptimSettings) -> optax.GradientTransformation:
    if o.schedule == "constant":
        lr = o.learning_rate
    elif o.schedule == "cosine":
        warmup = max(o.warmup_steps, 1)
        lr = optax.warmup_cosine_decay_schedule(0.0, o.learning_rate, warmup, max(o.steps, warmup + 1))
    else:
        raise ValueError(f"unknown schedule {o.schedule!r}; use 'constant' or 'cosine'")
    adam = optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(o.grad_clip), adam) if o.grad_clip > 0 else adam


def _to_json(x):
    return json.loads(json.dumps(dataclasses.asdict(x), default=str))


@dataclasses.dataclass
class TrainedRun:
    """What a run's training stages leave for its calibration and evaluation."""

    meta: dict  # the checkpoint meta (model, optim, data, baseline)
    variables: dict  # the DRN's final variables (the joint stage's, when it ran)
    raft: object  # the RAFT flow source (FlowNet) or None
    normal_network: object  # the normal net (a callable) or None
    checkpoint_dir: Path  # where the final DRN checkpoint lies
    timings: dict


def run_experiment(workdir: Path, s: RunSettings, cache_dir: Path | None = None) -> dict:
    """Train the DRN on s.data.train and evaluate it on s.data.eval; returns the eval summary.
    `cache_dir` (default WORKDIR/cache) holds the triangulated keyframes; runs on the same data
    may share it."""
    workdir = Path(workdir)
    run = train_run(workdir, s, cache_dir)
    d, lead, progress = s.data, jax.process_index() == 0, s.loop.progress and jax.process_index() == 0
    args = (run.meta, run.variables, d, run.raft, run.normal_network, run.meta["baseline"], progress)
    sigma_scale = 1.0
    if lead and d.calibrate:
        t0 = time.perf_counter()
        sigma_scale = _calibrate(run.checkpoint_dir, *args)
        run.timings["calibrate_s"] = time.perf_counter() - t0
    if not lead or not d.eval:
        return {}
    t0 = time.perf_counter()
    out, summaries, results = _evaluate_and_write(workdir, "eval", *args, sigma_scale)
    run.timings["eval_s"] = time.perf_counter() - t0
    write_json(workdir / "timings.json", run.timings)
    if s.figures:
        for res in results:
            refinement_panel(res, workdir / f"panel_{res.name}.png")
        sparsification_plot(summaries, workdir / "sparsification.png")
    return out


def train_run(workdir: Path, s: RunSettings, cache_dir: Path | None = None) -> TrainedRun:
    """The training stages of `run_experiment` (flow, normals, DRN, joint; each resumable), with
    the checkpoints and logs they write to WORKDIR."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    apply_compile_settings(s)
    lead = jax.process_index() == 0
    progress = s.loop.progress and lead
    if lead:
        write_json(workdir / "settings.json", _to_json(s))
    d = s.data
    devices = s.loop.num_devices or jax.local_device_count()
    if s.model.irm == "solver" and (devices > 1 or jax.process_count() > 1):
        # optimistix's checkpointed while loop fails to trace under pmap ("Closure-converted
        # function called with different dynamic arguments"), with or without our vmap.
        raise ValueError("the 'solver' IRM variant trains on one device only (optimistix's solver "
                         "loop does not trace under pmap); set config.loop.num_devices=1")
    cache_dir = (Path(cache_dir) if cache_dir else workdir / "cache") if d.cache else None
    timings, raft, raft_meta = {}, None, None
    if d.flow.startswith("raft"):
        f = s.flow
        if not (f.enabled and (f.synthetic_steps or f.real_steps)) and not f.init:
            raise ValueError(f"flow source {d.flow!r} needs RAFT weights: enable the flow stage "
                             "(config.flow.enabled with synthetic_steps or real_steps) or give "
                             "config.flow.init")
        t0 = time.perf_counter()
        # Without the stage, only the imported weights (no training phase).
        stage = f if f.enabled else dataclasses.replace(f, synthetic_steps=0, real_steps=0)
        raft = train_flow(workdir, stage, d.train, d, s.loop, s.seed)
        timings["flow_s"] = time.perf_counter() - t0
        ckpt = flow_checkpoint(workdir) if f.enabled else None
        raft_meta = {"variant": f.variant, "eval_iters": f.eval_iters,
                     "weights": portable_path(ckpt if ckpt else Path(f.init), workdir),
                     "from_checkpoint": ckpt is not None}
    elif s.flow.enabled:
        raise ValueError(f"the flow stage trains RAFT, but config.data.flow is {d.flow!r}: "
                         "use raft or raft_flip")
    joint = s.joint.enabled and s.joint.steps > 0
    if joint and raft is None:
        raise ValueError(f"the joint stage fine-tunes RAFT with the DRN, but config.data.flow is {d.flow!r}: "
                         "use raft or raft_flip (with the flow stage or config.flow.init)")
    normal_network, normal_meta = None, None
    if d.normals == "network":
        t0 = time.perf_counter()
        normal_network = train_normal_stage(workdir, s.normal_net, d.train, d.size, s.loop, s.seed, progress)
        timings["normals_s"] = time.perf_counter() - t0
        normal_meta = {"weights": portable_path(workdir / f"checkpoints_{NORMAL_STAGE}", workdir)}
    t0 = time.perf_counter()
    train = prepared_training(s, workdir, cache_dir, raft=raft, normal_network=normal_network,
                              progress=progress)
    timings["data_s"] = time.perf_counter() - t0
    if lead:
        sets = f", {len(d.train_offsets)} view offset sets" if d.train_offsets else ""
        crops = f" (random {d.train_crop[0]}x{d.train_crop[1]} crops)" if d.train_crop else ""
        print(f"training examples: {len(train)} keyframes of {len(train.entries)} range(s) at "
              f"{d.size[0]}x{d.size[1]}{crops}{sets}, flow {d.flow}, normals {d.normals} ({train.directory})")

    # The classical baseline's window and weights, chosen on (up to 10) training keyframes.
    pick = [train[int(i)] for i in np.linspace(0, len(train) - 1, min(10, len(train))).astype(int)]
    picked = {k: np.stack([p[k] for p in pick]) for k in ("tri_depth", "confidence", "gt_depth")}
    choice = choose_baseline(picked["tri_depth"][..., 0], picked["confidence"][..., 0],
                             picked["confidence"][..., 1], picked["gt_depth"], s.baseline_windows)
    baseline = {"window": choice["window"], "weighting": choice["weighting"]}

    meta = {"model": _to_json(s.model), "optim": _to_json(s.optim),
            "data": {"normals": d.normals, "flow": d.flow, "size": list(d.size), "raft": raft_meta,
                     "normal_net": normal_meta},
            "baseline": baseline}
    model, loss_fn_for, batches = drn_stage(s, train)
    first = train[0]
    x = {k: jnp.asarray(first[k][None]) for k in ("image", "normals", "tri_depth", "confidence")}
    variables = init_variables(model, jax.random.key(s.seed), x["image"], x["normals"], x["tri_depth"],
                               x["confidence"])
    if s.optim.init:
        meta["init"] = portable_path(Path(s.optim.init), workdir)
        if not _has_checkpoint(workdir / "checkpoints"):  # a resumed run restores its own weights
            variables = initial_drn_variables(Path(s.optim.init), variables)
    t0 = time.perf_counter()
    variables, records = fit("drn", loss_fn_for, make_optimizer(s.optim),
                             variables, batches, workdir, s.loop, loss_reduction="sum", meta=meta,
                             checkpoint_dir=workdir / "checkpoints", loss_figure=s.figures)
    timings["train_s"] = time.perf_counter() - t0
    if joint:
        # (A resumed run evaluated the separate stages already.)
        if s.joint.evaluate_before and lead and d.eval and not (workdir / "eval_before_joint.json").exists():
            t0 = time.perf_counter()
            _evaluate_and_write(workdir, "eval_before_joint", meta, variables, d, raft, normal_network,
                                baseline, progress)
            timings["eval_before_joint_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        variables, raft = _train_joint(workdir, s, meta, variables, raft, normal_network, progress)
        timings["joint_s"] = time.perf_counter() - t0
    return TrainedRun(meta, variables, raft, normal_network,
                      workdir / ("checkpoints_joint" if joint else "checkpoints"), timings)


def _has_checkpoint(directory: Path) -> bool:
    if not directory.is_dir():
        return False
    ckpt = Checkpointer(directory)
    try:
        return ckpt.latest_step() is not None
    finally:
        ckpt.close()


def initial_drn_variables(workdir: Path, template: dict) -> dict:
    """The DRN variables of the run at `workdir` (a training WORKDIR, joint stage included, or
    `jaxmvd convert`'s output), checked against `template` (this run's freshly initialised
    variables): same tree, same shapes."""
    try:
        _, variables, _, _ = load_trained(workdir, raft=False)
    except FileNotFoundError as error:
        raise FileNotFoundError(f"config.optim.init={str(workdir)!r}: {error}") from None

    def shapes(tree):
        leaves = jax.tree_util.tree_leaves_with_path(tree)
        return {jax.tree_util.keystr(path): np.shape(x) for path, x in leaves}

    want, got = shapes(template), shapes(variables)
    if want != got:
        differ = sorted(k for k in want.keys() | got.keys() if want.get(k) != got.get(k))
        raise ValueError(f"config.optim.init: the DRN in {workdir} is not this run's network "
                         f"({len(differ)} parameters differ, e.g. {differ[:3]}); give the same "
                         "model.width and model.irm")
    return jax.tree.map(lambda t, v: jnp.asarray(v, t.dtype), template, variables)


def prepared_training(s: RunSettings, workdir: Path, cache_dir: Path | None, *, raft=None,
                      normal_network=None, progress: bool = False):
    """The prepared cache of s.data.train that `train_run` trains the DRN on (preparing what is
    missing): s.data.prepared, else CACHE_DIR/prepared (WORKDIR/cache/prepared)."""
    d = s.data
    cache_dir = (Path(cache_dir) if cache_dir else Path(workdir) / "cache") if d.cache else None
    root = Path(d.prepared) if d.prepared else (cache_dir or Path(workdir) / "cache") / "prepared"
    return prepared_cache(d.train, d, root, raft=raft, normal_network=normal_network, progress=progress,
                          strict=d.strict)


def training_drn(s: RunSettings) -> DRN:
    """The DRN that `train_run` trains for settings s."""
    return drn_model({"model": _to_json(s.model), "optim": _to_json(s.optim)}, evaluation=False)


def drn_stage(s: RunSettings, train) -> tuple[DRN, Callable, GrainBatches]:
    """The DRN stage's network, loss function (`loss_fn_for(axis_name)`) and training batches (step
    -> batch) on the prepared cache `train`: one construction for the training and for whatever must
    compute its very gradient (the IRM comparison's gradient pairs)."""
    d = s.data
    model = training_drn(s)
    groups = cache_groups(train) if d.balance == "range" else None
    batches = GrainBatches(train, s.optim.batch_size, s.loop.steps, s.seed, d.flip, d.train_crop or None,
                           groups, workers=d.loader_workers, scale=d.scale_augment or None,
                           photometric=d.photometric_augment, zoom=d.zoom_augment or None)

    def loss_fn_for(axis_name):
        return drn_loss_fn(model.clone(axis_name=axis_name), s.optim.loss, s.optim.loss_error,
                           s.optim.scale_loss_weight)

    return model, loss_fn_for, batches


def _gated_refiner(meta: dict, variables, d: DataSettings, normal_network):
    """The run's refiner with its triangulation gate and the triangulation's error in sigma
    (config.model.keep_triangulation, triangulation_sigma), as a loaded checkpoint runs it
    (`jaxmvd.inference.load.Member.refiner`)."""
    tau, weight = (meta["model"].get(k, 0.0) for k in ("keep_triangulation", "triangulation_sigma"))
    post = post_settings(tau, weight, meta["optim"]["loss_error"] == "relative")
    return make_refiner(drn_model(meta, evaluation=True), variables, normal_source=d.normals,
                        normal_network=normal_network, post=post)


def _calibrate(checkpoint_dir: Path, meta: dict, variables, d: DataSettings, raft, normal_network, baseline,
               progress: bool) -> float:
    """Fit the post-hoc sigma scale on d.calibrate (held-out frames of the training sources),
    store it beside the final checkpoint, and return it."""
    refiner = _gated_refiner(meta, variables, d, normal_network)
    _, results = evaluate_ranges(refiner, d.calibrate, size=d.size, policy=d.policy, offsets=d.offsets,
                                 num_views=d.num_views, flow=d.flow, baseline=baseline, raft=raft,
                                 sigma_relative=meta["optim"]["loss_error"] == "relative", progress=progress)
    calibration = fit_calibration(results)
    ckpt = Checkpointer(checkpoint_dir)
    step = ckpt.latest_step()
    ckpt.close()
    path = write_calibration(checkpoint_dir, step, calibration)
    c = calibration
    print(f"sigma calibration on {c['keyframes']} keyframes of {', '.join(c['fitted_on'])}: scale "
          f"{c['sigma_scale']:.3f} (NLL {c['nll_raw']:.3f} -> {c['nll']:.3f}; 90 % interval covers "
          f"{c['coverage_raw']['90']:.1f} -> {c['coverage']['90']:.1f} %) -> {path}")
    return c["sigma_scale"]


def _evaluate_and_write(workdir: Path, name: str, meta: dict, variables, d: DataSettings, raft,
                        normal_network, baseline, progress: bool, sigma_scale: float = 1.0):
    """Evaluate on d.eval (sigma times `sigma_scale`), print the tables and write WORKDIR/NAME.json
    and NAME.md."""
    refiner = _gated_refiner(meta, variables, d, normal_network)
    summaries, results = evaluate_ranges(refiner, d.eval, size=d.size, policy=d.policy, offsets=d.offsets,
                                         num_views=d.num_views, flow=d.flow, baseline=baseline, raft=raft,
                                         sigma_relative=meta["optim"]["loss_error"] == "relative",
                                         progress=progress, sigma_scale=sigma_scale)
    report = format_tables(summaries, d.size, baseline)
    print(report)
    out = json_summary(summaries)
    (workdir / f"{name}.json").write_text(json.dumps(out, indent=2) + "\n")
    (workdir / f"{name}.md").write_text(report + "\n")
    return out, summaries, results


def _train_joint(workdir: Path, s: RunSettings, meta: dict, drn_variables, raft, normal_network,
                 progress: bool):
    """The joint stage (`jaxmvd.train.joint`): (DRN variables, RaftFlow) after fine-tuning both."""
    d, j = s.data, s.joint
    examples = posed_keyframes(d.train, size=d.size, policy=d.policy, offsets=d.offsets,
                               num_views=d.num_views, views=None, progress=progress, desc="joint keyframes")
    batches = Batches(examples, j.batch_size, s.seed, False, jax.process_index(), jax.process_count())
    model = drn_model(meta, evaluation=False)
    settings = dataclasses.replace(s.loop, steps=j.steps)

    def loss_fn_for(axis_name):
        return joint_loss_fn(raft.model.clone(axis_name=axis_name), model.clone(axis_name=axis_name),
                             iters=j.iters or raft.iters, normal_source=d.normals,
                             normal_network=normal_network, kind=s.optim.loss,
                             error=s.optim.loss_error, flow_weight=j.flow_weight)

    start = joint_variables(raft.variables, drn_variables)
    variables, _ = fit("joint", loss_fn_for, joint_optimizer(j), start, batches, workdir, settings,
                       loss_reduction="sum", meta={**meta, "joint": _to_json(j)})
    raft_variables, drn_variables = split_variables(variables)
    return drn_variables, dataclasses.replace(raft, variables=raft_variables, _apply={})
