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
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxmvd.evaluation.refined import format_tables, json_summary, run_keyframes, summarize
from jaxmvd.evaluation.report import refinement_panel, sparsification_plot
from jaxmvd.models import DRN
from jaxmvd.models.drn import DEPTH_SCALES
from jaxmvd.pipeline import choose_baseline, make_refiner
from jaxmvd.train.checkpoint import Checkpointer
from jaxmvd.train.data import Batches, DRNBatches, FrameRange, concatenate, triangulated_keyframes
from jaxmvd.train.drn import drn_loss_fn
from jaxmvd.train.flow_stage import FlowSettings, flow_checkpoint, posed_keyframes, train_flow
from jaxmvd.train.joint import JointSettings, joint_loss_fn, joint_optimizer, joint_variables, split_variables
from jaxmvd.train.loop import LoopSettings, fit
from jaxmvd.train.normals import STAGE as NORMAL_STAGE
from jaxmvd.train.normals import NormalSettings, load_normal_network, train_normal_stage


@dataclass(frozen=True)
class DataSettings:
    train: tuple[FrameRange, ...]
    eval: tuple[FrameRange, ...]
    size: tuple[int, int] = (240, 320)
    policy: str = "fixed"
    offsets: tuple[int, ...] = ()  # (): each sequence's default (`jaxmvd.data.catalog`)
    num_views: int = 4
    flow: str = "dis"
    normals: str = "tri_depth"
    flip: bool = True
    cache: bool = True
    balance: str = "none"  # none: every keyframe equally often | range: every training range equally often
    # DRN training only: each training keyframe triangulated once per offset set (views at
    # other baselines give other errors on the same image); (): `offsets` alone. Evaluation
    # always uses `offsets`.
    train_offsets: tuple[tuple[int, ...], ...] = ()

    def __post_init__(self):
        if self.balance not in ("none", "range"):
            raise ValueError(f"config.data.balance={self.balance!r}; use 'none' or 'range'")
        for o in self.train_offsets:
            if len(o) != self.num_views or 0 in o or len(set(o)) != len(o):
                raise ValueError(f"config.data.train_offsets: {tuple(o)} must be {self.num_views} distinct "
                                 f"non-zero frame offsets (config.data.num_views)")
        if self.train_offsets and self.policy != "fixed":
            raise ValueError("config.data.train_offsets needs config.data.policy='fixed' (the adaptive "
                             "policy chooses its views by baseline, not by offset)")


@dataclass(frozen=True)
class ModelSettings:
    irm: str = "surrogate"
    iterations: int = 3  # K in training
    eval_iterations: int = 0  # K at evaluation (0: as in training)
    width: str = "small"  # a DRN config name: tiny | small | reference
    remat: bool = False
    solver_steps: int = 4  # the `solver` IRM: optimistix steps per IRM step, and its adjoint
    solver_adjoint: str = "recursive"  # recursive (unrolled) | implicit (IFT)
    # none: metric inputs (the reference) | median: inputs in units of each keyframe's median
    # triangulated depth, outputs scaled back | median_global: median plus one learned scale
    # correction per keyframe (see jaxmvd.models.DRN)
    depth_scale: str = "none"
    global_log_scale: bool = False  # median_global: also one learned log-scale offset per keyframe

    def __post_init__(self):
        if self.depth_scale not in DEPTH_SCALES:
            raise ValueError(f"config.model.depth_scale={self.depth_scale!r}; use one of {DEPTH_SCALES}")
        if self.global_log_scale and self.depth_scale != "median_global":
            raise ValueError("config.model.global_log_scale=True needs "
                             "config.model.depth_scale=median_global")


@dataclass(frozen=True)
class OptimSettings:
    steps: int = 1000
    batch_size: int = 4  # global
    learning_rate: float = 1e-4
    schedule: str = "constant"  # constant (the reference) | cosine (with warm-up)
    warmup_steps: int = 0
    grad_clip: float = 0.0  # 0: none (the reference)
    loss: str = "laplace"  # laplace | l1 | laplace_decoupled (see jaxmvd.losses.refinement_loss)
    loss_error: str = "absolute"  # absolute (the reference) | relative
    # > 0: weight of `keyframe_scale_loss` on median_global's per-keyframe scale (DRN stage only)
    scale_loss_weight: float = 0.0


@dataclass(frozen=True)
class RunSettings:
    data: DataSettings
    model: ModelSettings = field(default_factory=ModelSettings)
    optim: OptimSettings = field(default_factory=OptimSettings)
    loop: LoopSettings = field(default_factory=lambda: LoopSettings(steps=0))
    flow: FlowSettings = field(default_factory=FlowSettings)
    joint: JointSettings = field(default_factory=JointSettings)
    normal_net: NormalSettings = field(default_factory=NormalSettings)
    seed: int = 0
    baseline_windows: tuple[int, ...] = (3, 5, 7, 11)
    figures: bool = True

    def __post_init__(self):
        if self.optim.scale_loss_weight < 0:
            raise ValueError(f"config.optim.scale_loss_weight={self.optim.scale_loss_weight} must be >= 0")
        if self.optim.scale_loss_weight > 0 and self.model.depth_scale != "median_global":
            raise ValueError("config.optim.scale_loss_weight > 0 needs "
                             "config.model.depth_scale=median_global (it supervises that head's scale)")
        if self.optim.scale_loss_weight > 0 and self.joint.enabled:
            raise ValueError("config.optim.scale_loss_weight applies to the DRN stage only; "
                             "the joint stage does not use it")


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


def training_examples(ranges, d: DataSettings, cache_dir, progress, raft=None, normal_network=None) -> dict:
    """The triangulated keyframes (DRN inputs and GT) of frame ranges, cached in cache_dir, once
    per offset set of `d.train_offsets` (or with `d.offsets`); "range" holds each example's
    index into `ranges`."""
    parts = []
    for i, r in enumerate(ranges):
        for offsets in d.train_offsets or (d.offsets,):
            part = triangulated_keyframes(r, size=d.size, policy=d.policy, offsets=offsets,
                                          num_views=d.num_views, flow=d.flow, normals=d.normals,
                                          cache_dir=cache_dir, raft=raft, normal_network=normal_network,
                                          progress=progress)
            part["range"] = np.full(len(part["image"]), i)
            parts.append(part)
    return concatenate(parts)


def _to_json(x):
    return json.loads(json.dumps(dataclasses.asdict(x), default=str))


def drn_model(meta: dict, evaluation: bool) -> DRN:
    m = meta["model"]
    k = m["eval_iterations"] if evaluation and m["eval_iterations"] else m["iterations"]
    return DRN(irm=m["irm"], iterations=k, config=m["width"], remat=m["remat"] and not evaluation,
               solver_steps=m.get("solver_steps", 4), solver_adjoint=m.get("solver_adjoint", "recursive"),
               depth_scale=m.get("depth_scale", "none"), global_log_scale=m.get("global_log_scale", False),
               relative_log_scale=meta["optim"]["loss_error"] == "relative")


def run_experiment(workdir: Path, s: RunSettings, cache_dir: Path | None = None) -> dict:
    """Train the DRN on s.data.train and evaluate it on s.data.eval; returns the eval summary.
    `cache_dir` (default WORKDIR/cache) holds the triangulated keyframes; runs on the same data
    may share it."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    lead = jax.process_index() == 0
    progress = s.loop.progress and lead
    if lead:
        (workdir / "settings.json").write_text(json.dumps(_to_json(s), indent=2) + "\n")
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
                     "weights": str(ckpt.resolve()) if ckpt else str(Path(f.init).resolve()),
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
        normal_meta = {"weights": str((workdir / f"checkpoints_{NORMAL_STAGE}").resolve())}
    t0 = time.perf_counter()
    train = training_examples(d.train, d, cache_dir, progress, raft, normal_network)
    timings["data_s"] = time.perf_counter() - t0
    if lead:
        sets = f", {len(d.train_offsets)} view offset sets" if d.train_offsets else ""
        print(f"training examples: {len(train['image'])} keyframes at {d.size[0]}x{d.size[1]}{sets}, "
              f"flow {d.flow}, normals {d.normals}")

    # The classical baseline's window and weights, chosen on (up to 10) training keyframes.
    pick = np.linspace(0, len(train["image"]) - 1, min(10, len(train["image"]))).astype(int)
    choice = choose_baseline(train["tri_depth"][pick, ..., 0], train["confidence"][pick, ..., 0],
                             train["confidence"][pick, ..., 1], train["gt_depth"][pick], s.baseline_windows)
    baseline = {"window": choice["window"], "weighting": choice["weighting"]}

    meta = {"model": _to_json(s.model), "optim": _to_json(s.optim),
            "data": {"normals": d.normals, "flow": d.flow, "size": list(d.size), "raft": raft_meta,
                     "normal_net": normal_meta},
            "baseline": baseline}
    model = drn_model(meta, evaluation=False)
    x = {k: jnp.asarray(train[k][:1]) for k in ("image", "normals", "tri_depth", "confidence")}
    # Jitted: run eagerly, init would compile each of its hundreds of ops on its own.
    variables = jax.jit(model.init)(jax.random.key(s.seed), x["image"], x["normals"], x["tri_depth"],
                                    x["confidence"])
    groups = train["range"] if d.balance == "range" else None
    batches = DRNBatches(train, s.optim.batch_size, s.seed, d.flip, jax.process_index(), jax.process_count(),
                         groups)

    def loss_fn_for(axis_name):
        return drn_loss_fn(model.clone(axis_name=axis_name), s.optim.loss, s.optim.loss_error,
                           s.optim.scale_loss_weight)

    t0 = time.perf_counter()
    variables, records = fit("drn", loss_fn_for, make_optimizer(s.optim),
                             variables, batches, workdir, s.loop, loss_reduction="sum", meta=meta,
                             checkpoint_dir=workdir / "checkpoints")
    timings["train_s"] = time.perf_counter() - t0
    if joint:
        # (A resumed run evaluated the separate stages already.)
        if s.joint.evaluate_before and lead and d.eval and not (workdir / "eval_before_joint.json").exists():
            t0 = time.perf_counter()
            _evaluate_and_write(workdir, "eval_before_joint", meta, variables, d, raft, baseline, progress)
            timings["eval_before_joint_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        variables, raft = _train_joint(workdir, s, meta, variables, raft, progress)
        timings["joint_s"] = time.perf_counter() - t0
    if not lead or not d.eval:
        return {}
    t0 = time.perf_counter()
    out, summaries, results = _evaluate_and_write(workdir, "eval", meta, variables, d, raft, baseline,
                                                  progress)
    timings["eval_s"] = time.perf_counter() - t0
    (workdir / "timings.json").write_text(json.dumps(timings, indent=2) + "\n")
    if s.figures:
        for res in results:
            refinement_panel(res, workdir / f"panel_{res.name}.png")
        sparsification_plot(summaries, workdir / "sparsification.png")
    return out


def _evaluate_and_write(workdir: Path, name: str, meta: dict, variables, d: DataSettings, raft, baseline,
                        progress: bool):
    """Evaluate on d.eval, print the tables and write WORKDIR/NAME.json and NAME.md."""
    model = drn_model(meta, evaluation=True)
    summaries, results = evaluate_ranges(model, variables, meta, d.eval, d, progress, raft,
                                         load_normal_network(meta))
    report = format_tables(summaries, d.size, baseline)
    print(report)
    out = json_summary(summaries)
    (workdir / f"{name}.json").write_text(json.dumps(out, indent=2) + "\n")
    (workdir / f"{name}.md").write_text(report + "\n")
    return out, summaries, results


def _train_joint(workdir: Path, s: RunSettings, meta: dict, drn_variables, raft, progress: bool):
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
                             normal_network=load_normal_network(meta), kind=s.optim.loss,
                             error=s.optim.loss_error, flow_weight=j.flow_weight)

    start = joint_variables(raft.variables, drn_variables)
    variables, _ = fit("joint", loss_fn_for, joint_optimizer(j), start, batches, workdir, settings,
                       loss_reduction="sum", meta={**meta, "joint": _to_json(j)})
    raft_variables, drn_variables = split_variables(variables)
    return drn_variables, dataclasses.replace(raft, variables=raft_variables, _apply={})


def evaluate_ranges(model: DRN, variables, meta: dict, ranges, d: DataSettings, progress: bool = True,
                    raft=None, normal_network=None):
    """(summaries {name: summary}, results) of a trained DRN on frame ranges of sequences
    (normal_network: (model, variables) of the normal net, for the "network" normal source)."""
    refiner = make_refiner(model, variables, normal_source=meta["data"]["normals"],
                           normal_network=normal_network)
    relative = meta["optim"]["loss_error"] == "relative"
    summaries, results = {}, []
    for r in ranges:
        res = run_keyframes(r.sequence, r, size=d.size, policy=d.policy, offsets=d.offsets,
                            num_views=d.num_views, flow=d.flow, baseline=meta["baseline"], refiner=refiner,
                            raft=raft, sigma_relative=relative, progress=progress)
        if r.start > 0 or r.stop >= 0:
            res.name = f"{res.name}[{r.start}:{r.stop}]"
        summaries[res.name] = summarize(res)
        results.append(res)
    return summaries, results


def ensemble_mismatch(meta: dict, first: dict, keys=("flow",)) -> str | None:
    """Where an ensemble member's training data differ from the first member's, in the first of
    `keys` (data settings: "flow", "size"), as "KEY MINE, the first member's FIRST"; else None.
    Each member's DRN learnt its own flow's triangulations at its own size, and an ensemble runs
    all of them on one flow at one size."""
    for key in keys:
        # JSON keeps tuples as lists
        mine, theirs = (v if isinstance(v, str) else list(v) for v in (meta["data"][key], first["data"][key]))
        if mine != theirs:
            return f"{key} {mine}, the first member's {theirs}"
    return None


def load_trained(workdir: Path, step: int | None = None):
    """(DRN for evaluation, variables, meta, RaftFlow or None) of the checkpoint `step` (default:
    the latest) in WORKDIR/checkpoints_joint when the run had a joint stage, else in
    WORKDIR/checkpoints; the RAFT is the one the DRN was trained with, if its flow was RAFT's
    (the joint checkpoint holds both)."""
    joint_dir = Path(workdir) / "checkpoints_joint"
    joint = joint_dir.is_dir() and Checkpointer(joint_dir).latest_step() is not None
    ckpt = Checkpointer(joint_dir if joint else Path(workdir) / "checkpoints")
    variables, meta = ckpt.restore_variables(step)
    ckpt.close()
    r = meta["data"].get("raft")
    if not r:
        return drn_model(meta, evaluation=True), variables, meta, None
    from jaxmvd.models import RAFT
    from jaxmvd.models.raft import load_orbax_variables
    from jaxmvd.pipeline import RaftFlow

    if joint:
        raft_variables, variables = split_variables(variables)
    elif r["from_checkpoint"]:
        flow_ckpt = Checkpointer(Path(r["weights"]))
        raft_variables, _ = flow_ckpt.restore_variables()
        flow_ckpt.close()
    else:
        raft_variables = load_orbax_variables(r["weights"], r["variant"])
    raft = RaftFlow(RAFT(r["variant"]), raft_variables, r["eval_iters"])
    return drn_model(meta, evaluation=True), variables, meta, raft
