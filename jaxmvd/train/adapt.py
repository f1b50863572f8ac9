"""Self-supervised adaptation of a trained DRN to one posed sequence (`jaxmvd adapt`): no depth.

A user's sequence is another room and usually another sensor, and it rarely has ground truth;
its images and poses still say a lot about its depth. The DRN of a trained run is fine-tuned on
the sequence's own keyframes (the views `predict` would use) with three losses, each weighted in
`AdaptSettings` (0: off; the photometric loss alone by default, the best measured):

- self-labels: the triangulated depth where its own first-order relative error is at most tau
  (the triangulation gate's test): the L1 of the run's error (relative or absolute) at every
  IRM step, weighted as the run's loss weighs them; sigma is not trained on them;
- photometric: the views warped into the keyframe by the refined depth and the known poses,
  SSIM + L1, the per-pixel minimum over views with Monodepth2's auto-mask
  (`jaxmvd.losses.reprojection_loss`), every IRM step weighted alike;
- smoothness: edge-aware smoothness of mean-normalised inverse depth.

BatchNorm keeps the source's statistics (batches of crops of one room re-estimated them badly).
The sequence is opened without its depth maps (`jaxmvd.data.sequence.images_only`): no depth
file is read. Sigma keeps the source's post-hoc scale by default: labels that share the
triangulation's errors cannot tell how wrong a depth is (a refit on held-out keyframes'
self-labels, `calibrate_every`, made it overconfident; docs/results/adaptation.md).

The result is a normal run folder (WORKDIR/checkpoints with the source's meta plus an "adapted"
entry, metrics.jsonl, TensorBoard, loss_adapt.png, adapt.json) that `predict`, `evaluate` and
`--checkpoint` accept. An interrupted adaptation resumes from its last checkpoint; the same
command with more `--steps` adapts further (the learning rate is constant).
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from jaxmvd.checkpoint import Checkpointer, drn_model, resolve_path, write_calibration
from jaxmvd.data.sample import build_sample
from jaxmvd.data.sequence import images_only
from jaxmvd.inference.load import load_members
from jaxmvd.inference.outputs import read_json, write_json
from jaxmvd.inference.predict import _digest, weights_digest
from jaxmvd.losses import iteration_weights, refinement_loss, reprojection_loss, smoothness_loss
from jaxmvd.metrics.uncertainty import fit_sigma_scale, laplace_coverage, laplace_nll
from jaxmvd.pipeline import compute_flows, keyframe_normals, post_settings, triangulate_keyframe
from jaxmvd.pipeline.keyframe import (
    MIN_TRIANGULATED,
    gate_mask,
    is_scale_free,
    refine_inputs,
    sigma_metres,
)
from jaxmvd.pipeline.views import parallax_views, scene_depth_or_none
from jaxmvd.train.data import batch_indices, crop_windows
from jaxmvd.train.loop import fit
from jaxmvd.train.settings import LoopSettings

DEFAULT_TAU = 0.2  # the self-label test where the checkpoint has no gate of its own (the default's)
INPUTS_FILE = "adapt_inputs.npz"
RECORD_FILE = "adapt.json"


@dataclass(frozen=True)
class AdaptSettings:
    steps: int = 300
    batch_size: int = 4
    # Random (h, w) windows of the keyframes per example (the views stay whole); None: whole.
    crop: tuple[int, int] | None = (128, 160)
    learning_rate: float = 1e-4  # Adam, constant (so that more --steps continue a finished run)
    seed: int = 0
    # The loss weights. The photometric loss alone is the default: with the self-labels beside it
    # the adapted depth was worse on both sources (docs/results/adaptation.md).
    self_label: float = 0.0  # weight of the self-labels' L1 (Monodepth2-like runs: off)
    photometric: float = 1.0  # weight of the photometric reprojection loss
    smoothness: float = 0.0  # weight of the edge-aware smoothness (Monodepth2: 1e-3)
    tau: float | None = None  # the self-labels' relative-error test; None: the checkpoint's gate
    # The self-labels train the depth alone (L1 of the run's error) unless this: then sigma too,
    # through the run's Laplace loss (it learns the labels' disagreement, overconfident).
    self_label_sigma: bool = False
    # BatchNorm: "frozen" (the source's running statistics, in training as in evaluation) or
    # "batch" (statistics of each batch, running averages updated, as in training).
    batch_norm: str = "frozen"
    # Every n-th keyframe held out to refit sigma's scale on its self-labels; 0: keep the source's
    # scale (the default: self-labels share the triangulation's errors, and a refit on them made
    # sigma overconfident, docs/results/adaptation.md).
    calibrate_every: int = 0
    checkpoint_every: int = 100
    keep_checkpoints: int = 2
    progress: bool = True
    kill_at_step: int = -1  # fault injection for the resume test (the process exits after this step)

    def __post_init__(self):
        if self.steps < 0 or self.batch_size < 1:
            raise ValueError(f"steps must be >= 0 and batch_size >= 1, got {self.steps}, {self.batch_size}")
        weights = {"self_label": self.self_label, "photometric": self.photometric,
                   "smoothness": self.smoothness}
        bad = [k for k, w in weights.items() if not 0.0 <= w < float("inf")]
        if bad or not any(weights.values()):
            raise ValueError(f"loss weights must be finite and >= 0, one of them > 0; got {weights}")
        if not self.self_label and not self.photometric:
            # Nothing then ties the depth to the images: measured, it flattens (RMSE 6-10x the unadapted).
            raise ValueError("the smoothness loss alone flattens the depth (docs/results/adaptation.md); "
                             "turn on the photometric loss or the self-labels beside it")
        if not 0.0 < self.learning_rate < float("inf"):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.batch_norm not in ("frozen", "batch"):
            raise ValueError(f"batch_norm must be 'frozen' or 'batch', got {self.batch_norm!r}")
        if self.tau is not None and not 0.0 < self.tau < float("inf"):
            raise ValueError(f"tau must be a relative error > 0, got {self.tau}")


def _record(seq, planned: dict, source: Path, member, size, flow: str, s: AdaptSettings) -> dict:
    """What an adaptation's result depends on; a WORKDIR holding another is refused."""
    settings = {k: v for k, v in asdict(s).items()
                if k not in ("steps", "progress", "kill_at_step", "checkpoint_every", "keep_checkpoints")}
    return {"sequence": str(seq.root), "frames": _digest(list(seq.names)),
            "poses": _digest(np.asarray(seq.cam_to_world, np.float64)),
            "intrinsics": _digest(np.asarray(seq.intrinsics, np.float64)),
            "views": {str(seq.names[k]): [str(seq.names[v]) for v in views] for k, views in planned.items()},
            "source": str(Path(source).resolve()), "source_weights": weights_digest(member.variables),
            "size": list(size), "flow": flow, "settings": _digest(settings)}


def _check_record(workdir: Path, record: dict) -> None:
    path = workdir / RECORD_FILE
    if not path.is_file():
        if (workdir / "checkpoints").is_dir():
            raise ValueError(f"{workdir} holds checkpoints but no {RECORD_FILE}: not an adaptation; use "
                             "another --workdir")
        return
    before = read_json(path, "the record of the adaptation in this folder").get("inputs", {})
    changed = sorted(k for k in set(before) | set(record) if before.get(k) != record.get(k))
    if changed:
        raise ValueError(f"{workdir} holds an adaptation of other inputs ({', '.join(changed)} changed; "
                         f"{path}); use another --workdir, or delete it")


def prepare_inputs(seq, planned: dict[int, list[int]], member, size, flow: str, tau: float,
                   progress: bool = True) -> dict[str, np.ndarray]:
    """The fine-tuning's examples, one per keyframe, from images and poses only: the DRN's
    inputs (image, normals, tri_depth, confidence), depth_range [2], the self-labels [H, W]
    (tri_depth where the gate's test at `tau` holds, else 0), the views [V, H, W, 3] (uint8),
    K [3, 3] and rel_poses [V, 4, 4]. Keyframes with less than MIN_TRIANGULATED of their pixels
    triangulated are left out ("dropped": their names), and so are views too near their keyframe
    for the scene's depth (`jaxmvd.pipeline.views.parallax_views`: out of the triangulation and
    the photometric loss, `view_valid` [V])."""
    seq = images_only(seq)  # no depth file is opened from here on
    depth = scene_depth_or_none(seq, size)
    scale_free = is_scale_free(member.model.depth_scale)
    triangulate = jax.jit(triangulate_keyframe, static_argnames="scale_free")
    normals_of = jax.jit(lambda image, depth, K: keyframe_normals(member.normal_source, image, depth, K, None,
                                                                  member.normal_network))
    rows, dropped = [], []
    for k, views in tqdm(planned.items(), desc=f"adapt inputs {seq.root.name}", disable=not progress,
                         leave=False):
        sample = build_sample(seq, k, views, size)
        flows, valid = compute_flows(sample, flow, member.raft)
        view_valid = parallax_views(seq.cam_to_world, k, views, depth)
        valid = valid & view_valid[:, None, None]
        tri, depth_range = triangulate(jnp.asarray(flows), jnp.asarray(sample["K"]),
                                       jnp.asarray(sample["rel_poses"]), jnp.asarray(valid),
                                       scale_free=scale_free)
        if float(jnp.mean(tri.depth > 0)) < MIN_TRIANGULATED:
            dropped.append(seq.names[k])
            continue
        image = sample["images"][0] / 255.0
        normals = normals_of(jnp.asarray(image[None], jnp.float32), tri.depth[None],
                             jnp.asarray(sample["K"])[None])
        labels = jnp.where(gate_mask(tri.depth, tri.residual, tri.sqrt_hessian, tau), tri.depth, 0.0)
        rows.append({
            "image": np.clip(np.round(sample["images"][0]), 0, 255).astype(np.uint8),
            "views": np.clip(np.round(sample["images"][1:]), 0, 255).astype(np.uint8),
            "normals": np.asarray(normals[0], np.float32),
            "tri_depth": np.asarray(tri.depth, np.float32)[..., None],
            "confidence": np.stack([np.asarray(tri.residual), np.asarray(tri.sqrt_hessian)],
                                   -1).astype(np.float32),
            "labels": np.asarray(labels, np.float32), "depth_range": np.asarray(depth_range, np.float32),
            "K": sample["K"].astype(np.float32), "rel_poses": sample["rel_poses"].astype(np.float32),
            "view_valid": view_valid, "keyframe": np.int64(k),
        })
    if not rows:
        raise ValueError(f"{seq.root}: no keyframe has {100 * MIN_TRIANGULATED:g} % of its pixels "
                         "triangulated "
                         f"({', '.join(dropped[:5])}{'...' if len(dropped) > 5 else ''}): its views give no "
                         "parallax (a paused camera, copied poses?), so there is nothing to adapt to. "
                         "`jaxmvd check` shows the views' baselines")
    # Keyframes with fewer views (the baseline policy) are padded to the most: padded views are
    # the keyframe itself at the identity pose, left out of the loss by `view_valid`.
    num_views = max(len(r["views"]) for r in rows)
    for r in rows:
        pad = num_views - len(r["views"])
        r["view_valid"] = np.concatenate([r["view_valid"], np.zeros(pad, bool)])
        r["views"] = np.concatenate([r["views"], np.repeat(r["image"][None], pad, 0)])
        eye = np.broadcast_to(np.eye(4, dtype=np.float32), (pad, 4, 4))
        r["rel_poses"] = np.concatenate([r["rel_poses"], eye])
    out = {key: np.stack([r[key] for r in rows]) for key in rows[0]}
    out["dropped"] = np.asarray(dropped, dtype=str)
    return out


@jax.jit
def _photometric_used(depth, image, views, K, rel_poses, view_valid):
    # Untriangulated pixels at the keyframe's median depth (every kept keyframe has some): the
    # share is a test of the views, not a loss.
    median = jnp.nanmedian(jnp.where(depth > 0, depth, jnp.nan))
    depth = jnp.where(depth > 0, depth, median)
    _, used = reprojection_loss(depth[None], image[None], views[None], K[None], rel_poses[None],
                                jnp.zeros((1, 2), jnp.int32), view_valid[None])
    return used


def photometric_share(examples: dict) -> float:
    """Share of the examples' pixels where the photometric loss is used at all at the triangulated
    depth (Monodepth2's auto-mask, `reprojection_error`): 0 where no view differs from its
    keyframe more than unwarped (a static camera), and adapting would train at loss 0."""
    e = examples
    shares = [float(_photometric_used(e["tri_depth"][i, ..., 0], e["image"][i] / 255.0, e["views"][i] / 255.0,
                                      e["K"][i], e["rel_poses"][i], e["view_valid"][i]))
              for i in range(len(e["image"]))]
    return float(np.mean(shares)) if shares else 0.0


class AdaptBatches:
    """Step -> batch of the adaptation (a pure function of the step, as `fit` needs): examples
    drawn epoch by epoch (`batch_indices`), random crop windows (`crop_windows`); no flips (the
    photometric loss needs the real camera's geometry)."""

    keys = ("image", "normals", "tri_depth", "confidence", "labels", "depth_range", "views", "view_valid",
            "K", "rel_poses")

    def __init__(self, examples: dict, batch_size: int, seed: int, crop):
        self.examples, self.batch_size, self.seed = examples, batch_size, seed
        self.size = examples["image"].shape[1:3]
        self.crop = None if crop is None or tuple(crop) == tuple(self.size) else tuple(crop)
        if self.crop is not None and not all(0 < c <= n for c, n in zip(self.crop, self.size)):
            raise ValueError(f"crop {tuple(crop)} does not fit keyframes of {tuple(self.size)}")

    def __call__(self, step: int) -> dict:
        n = len(self.examples["image"])
        idx, _ = batch_indices(step, self.batch_size, n, self.seed)
        batch = {k: self.examples[k][idx] for k in self.keys}
        batch["image"] = batch["image"].astype(np.float32) / 255.0
        batch["views"] = batch["views"].astype(np.float32) / 255.0
        corners = np.zeros((self.batch_size, 2), np.int32)
        if self.crop is not None:
            corners = crop_windows(step, self.batch_size, self.size, self.crop, self.seed).astype(np.int32)
            h, w = self.crop
            for key in ("image", "normals", "tri_depth", "confidence", "labels"):
                batch[key] = np.stack([x[r:r + h, c:c + w] for x, (r, c) in zip(batch[key], corners)])
        batch["corners"] = corners
        return batch


def adapt_loss_fn(model, loss: str, error: str, s: AdaptSettings):
    """`loss_fn(params, batch_stats, batch)` of the adaptation for the train core: the weighted
    sum of the three losses (a sum over the batch, as the DRN's), each also a metric."""

    def loss_fn(params, batch_stats, batch):
        variables = {"params": params, "batch_stats": batch_stats}
        x = (batch["image"], batch["normals"], batch["tri_depth"], batch["confidence"])
        if s.batch_norm == "frozen":
            # The source's BatchNorm statistics, not a batch of crops of one room's: with them
            # re-estimated, the smoke test's refined RMSE tripled whatever the losses were.
            out, updates = model.apply(variables, *x, train=False), {"batch_stats": batch_stats}
        else:
            out, updates = model.apply(variables, *x, train=True, mutable=["batch_stats"])
        depth = out["depth"][..., 0]  # [K+1, B, h, w]
        lo, hi = (batch["depth_range"][None, :, i, None, None] for i in (0, 1))
        # The warp needs a depth in front of the camera: the refiner's clip (the linear head may
        # go negative); its gradient passes inside the range.
        clipped = jnp.clip(depth, lo, hi)
        weights = iteration_weights(depth.shape[0])
        metrics, total = {}, 0.0
        if s.self_label:
            # The depth only (L1 of the run's error): sigma learnt on labels that share the
            # triangulation's errors learns their disagreement with it, not the depth's error (a
            # first study run's 90 % interval covered 16 % of RedKitchen's pixels).
            kind = loss if s.self_label_sigma else "l1"
            labelled, _ = refinement_loss(out["depth"], out["log_scale"], batch["labels"], kind=kind,
                                          error=error)
            metrics["self_label_loss"] = labelled
            total = total + s.self_label * labelled
        if s.photometric:
            per_step = [reprojection_loss(d, batch["image"], batch["views"], batch["K"], batch["rel_poses"],
                                          batch["corners"], batch["view_valid"]) for d in clipped]
            photometric = jnp.sum(weights * jnp.stack([p[0] for p in per_step]))
            metrics["photometric_loss"] = photometric
            metrics["photometric_used"] = per_step[-1][1]
            total = total + s.photometric * photometric
        if s.smoothness:
            smooth = jnp.sum(weights * jnp.stack([smoothness_loss(d, batch["image"]) for d in clipped]))
            metrics["smoothness_loss"] = smooth
            total = total + s.smoothness * smooth
        return total, (updates["batch_stats"], metrics)

    return loss_fn


def _portable_meta(meta: dict, source: Path, workdir: Path, raft_variables) -> dict:
    """The source's meta for a run in `workdir`: weight folders it names made absolute (they lie
    in the source's WORKDIR); a joint source's RAFT written to WORKDIR/raft."""
    meta = copy.deepcopy(meta)
    meta.pop("sigma_calibration", None)
    data = meta["data"]
    if data.get("normal_net"):
        data["normal_net"]["weights"] = str(resolve_path(data["normal_net"]["weights"], source).resolve())
    if data.get("raft"):
        if raft_variables is not None:
            ckpt = Checkpointer(workdir / "raft", keep=1)
            if ckpt.latest_step() is None:
                ckpt.save(0, raft_variables, {})
            ckpt.close()
            data["raft"] = {**data["raft"], "weights": "raft", "from_checkpoint": True}
        else:
            data["raft"]["weights"] = str(resolve_path(data["raft"]["weights"], source).resolve())
    return meta


def calibrate_on_self_labels(model, variables, examples: dict, member, tau: float) -> dict:
    """Sigma's post-hoc scale from `examples` (keyframes the fine-tuning never saw) without GT:
    the NLL-optimal scale of the refined depth (the gate off: at gated pixels it would be the
    label itself) against the self-labels, sigma with the triangulation's error term as
    predict computes it. The labels are noisy (up to tau relative error), which makes the
    scale conservative; docs/results/adaptation.md measures the coverage it gives."""
    post = post_settings(0.0, member.triangulation_sigma, member.sigma_relative, 1.0)
    run = jax.jit(lambda v, x, r: refine_inputs(model, v, x, r, post))
    errors, sigmas = [], []
    for i in range(len(examples["image"])):
        x = {"image": examples["image"][i:i + 1].astype(np.float32) / 255.0,
             "normals": examples["normals"][i:i + 1], "tri_depth": examples["tri_depth"][i:i + 1],
             "confidence": examples["confidence"][i:i + 1]}
        out = jax.device_get(run(variables, x, examples["depth_range"][i:i + 1]))
        depth = out["depth"][-1, 0]
        sigma = sigma_metres(out["log_scale"][-1, 0], depth, member.sigma_relative)
        labels = examples["labels"][i]
        mask = labels > 0
        errors.append(np.abs(depth - labels)[mask])
        sigmas.append(sigma[mask])
    err, sigma = np.concatenate(errors), np.concatenate(sigmas)
    if not err.size:
        raise ValueError("no self-labelled pixel in the held-out keyframes")
    scale = fit_sigma_scale(err, sigma)
    return {"sigma_scale": scale, "fitted_on": "self-labels of held-out keyframes (no GT)",
            "keyframes": int(len(examples["image"])), "pixels": int(err.size), "tau": tau,
            "nll_raw": laplace_nll(err, sigma), "nll": laplace_nll(err, scale * sigma),
            "coverage_raw": laplace_coverage(err, sigma), "coverage": laplace_coverage(err, scale * sigma)}


def _split(n: int, every: int) -> tuple[np.ndarray, np.ndarray]:
    """(training, held-out) example indices: every `every`-th held out, none with every 0 or
    fewer than 2 keyframes."""
    idx = np.arange(n)
    if every <= 0 or n < 2:
        return idx, idx[:0]
    held = (idx % every) == every - 1
    if not held.any():
        held[-1] = True
    return idx[~held], idx[held]


def adapt_checkpoint(seq, planned: dict[int, list[int]], source: Path, workdir: Path, s: AdaptSettings,
                     size=None, flow: str | None = None, log=print) -> dict:
    """Fine-tune the DRN of the run `source` on `seq`'s keyframes {keyframe: views} without
    reading depth; write the run folder `workdir` (module docstring) and return its summary
    (also WORKDIR/adapt.json). `size` and `flow` default to the checkpoint's."""
    source, workdir = Path(source), Path(workdir)
    member = load_members([source])[0]
    size = tuple(size or member.size)
    flow = flow or member.flow
    tau = float(s.tau if s.tau is not None else (member.triangulation_gate or DEFAULT_TAU))
    record = _record(seq, planned, source, member, size, flow, s)
    workdir.mkdir(parents=True, exist_ok=True)
    _check_record(workdir, record)
    timings = {}

    t = time.perf_counter()
    inputs_path = workdir / INPUTS_FILE
    if inputs_path.is_file():  # a resumed run: the very examples it started with
        with np.load(inputs_path) as f:
            examples = {k: f[k] for k in f.files}
        # (inputs written before views were padded: every view is real)
        examples.setdefault("view_valid", np.ones(examples["rel_poses"].shape[:2], bool))
    else:
        examples = prepare_inputs(seq, planned, member, size, flow, tau, s.progress)
        tmp = inputs_path.with_name(inputs_path.name + ".tmp.npz")
        np.savez(tmp, **examples)
        tmp.replace(inputs_path)
    timings["prepare_s"] = time.perf_counter() - t
    dropped = [str(x) for x in examples.pop("dropped")]
    if dropped:
        log(f"left out {len(dropped)} keyframe(s) with nothing triangulated: {', '.join(dropped[:5])}")
    train_idx, held_idx = _split(len(examples["image"]), s.calibrate_every)
    train = {k: v[train_idx] for k, v in examples.items()}
    held = {k: v[held_idx] for k, v in examples.items()}
    labelled = float(np.mean(train["labels"] > 0))
    if s.photometric and not (s.self_label and labelled > 0):
        used = photometric_share(train)
        if used == 0.0:
            raise ValueError(f"{seq.root}: no pixel of the {len(train_idx)} training keyframes has a usable "
                             "photometric loss (every view matches its keyframe as well unwarped: a static "
                             "camera, or images that do not change), so there is nothing to adapt to")
    if s.self_label and labelled == 0.0:
        raise ValueError(f"{seq.root}: no triangulated pixel passes the self-label test (relative error <= "
                         f"{tau:g}) in the {len(train_idx)} training keyframes: use --self-label 0 (the "
                         "photometric loss alone), a larger --tau, or views with more parallax")

    model = drn_model(member.meta, evaluation=False)
    meta = _portable_meta(member.meta, source, workdir,
                          None if not member.meta["data"].get("raft") or member.raft is None
                          or not (source / "checkpoints_joint").is_dir() else member.raft.variables)
    meta["adapted"] = {"source": str(source.resolve()), "sequence": str(seq.root),
                       "keyframes": [str(seq.names[int(k)]) for k in train["keyframe"]],
                       "held_out": [str(seq.names[int(k)]) for k in held["keyframe"]],
                       "settings": {**asdict(s), "tau": tau}, "size": list(size), "flow": flow}
    meta["data"] = {**meta["data"], "size": list(size), "flow": flow}
    loss, error = member.meta["optim"].get("loss", "laplace"), member.meta["optim"]["loss_error"]
    loop = LoopSettings(steps=s.steps, checkpoint_every=s.checkpoint_every,
                        keep_checkpoints=s.keep_checkpoints, num_devices=1, progress=s.progress,
                        kill_at_step=s.kill_at_step)
    write_json(workdir / RECORD_FILE, {"inputs": record})
    log(f"adapting {source} to {seq.root.name}: {len(train_idx)} keyframes ({100 * labelled:.1f} % of their "
        f"pixels self-labelled at tau {tau:g}), {len(held_idx)} held out for sigma's scale; {s.steps} steps")
    t = time.perf_counter()
    variables, records = fit("adapt", lambda axis: adapt_loss_fn(model.clone(axis_name=axis), loss, error, s),
                             optax.adam(s.learning_rate), member.variables, AdaptBatches(train, s.batch_size,
                                                                                         s.seed, s.crop),
                             workdir, loop, loss_reduction="sum", meta=meta,
                             checkpoint_dir=workdir / "checkpoints")
    timings["train_s"] = time.perf_counter() - t

    eval_model = drn_model(meta, evaluation=True)
    if len(held_idx):
        calibration = calibrate_on_self_labels(eval_model, variables, held, member, tau)
    else:
        calibration = {"sigma_scale": member.sigma_scale, "fitted_on": f"the source run {source} (kept)"}
    path = write_calibration(workdir / "checkpoints", s.steps, calibration)
    c = calibration
    log(f"sigma scale {c['sigma_scale']:.3f} ({c['fitted_on']}"
        + (f", {c['pixels']} pixels: NLL {c['nll_raw']:.3f} -> {c['nll']:.3f})" if "pixels" in c else ")")
        + f" -> {path}")
    summary = {"inputs": record, "keyframes": len(train_idx), "held_out": len(held_idx), "dropped": dropped,
               "self_labelled_pct": 100 * labelled, "tau": tau, "steps": s.steps, "calibration": calibration,
               "timings": timings,
               "loss_first": records[0]["loss"] if records else None,
               "loss_last": records[-1]["loss"] if records else None}
    write_json(workdir / RECORD_FILE, summary)
    return summary
