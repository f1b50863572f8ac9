"""How much of the oracle's gain could other uncertainty rankings earn? Diagnostics behind
experiments/diagnose_uncertainty.py (its docstring says what each prints).

For a frame range (keyframes and views inside it, fixed offsets, the checkpoint's flow and
normal source, built as training builds them) `pooled_pixels` runs the trained DRN on every
keyframe and on its mirror image and pools the scored pixels (GT and a triangulated depth, as
`evaluate.py`); `rankings` gives each ranking's share of the oracle's RMSE gain at 90 % kept.
`refit_uncertainty_head` re-fits the uncertainty head alone (depth frozen) on other frames.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import numpy as np
import optax

from jaxmvd.data.keyframes import FrameRange
from jaxmvd.losses import refinement_loss
from jaxmvd.metrics import kept_rmse
from jaxmvd.models.drn import CONFIGS, UncertaintyHead
from jaxmvd.pipeline.keyframe import DEPTH_RANGE, sigma_metres
from jaxmvd.train.data import DRN_KEYS, flip_horizontally, triangulated_keyframes


def gain_share(err: np.ndarray, rank: np.ndarray, kept: float = 0.9) -> float:
    """1 - RMSE of the `kept` least-ranked pixels / RMSE of all."""
    rmse = kept_rmse(err, rank, (100, round(100 * kept)))
    return 1.0 - rmse[str(round(100 * kept))] / rmse["100"]


def keyframe_inputs(meta, raft, normal_network, r: FrameRange, progress: bool = True) -> dict:
    """DRN inputs of every keyframe of `r` from the training data path (`triangulated_keyframes`,
    not cached), with the checkpoint's flow and normal source."""
    d = meta["data"]
    return triangulated_keyframes(r, size=tuple(d["size"]), policy="fixed", offsets=(), num_views=4,
                                  flow=d["flow"], normals=d["normals"], raft=raft,
                                  normal_network=normal_network, progress=progress)


@functools.lru_cache(maxsize=4)  # one compilation per model, whatever its variables
def _jitted_apply(model):
    return jax.jit(lambda v, x: model.apply(v, x["image"], x["normals"], x["tri_depth"], x["confidence"]))


def pooled_pixels(model, variables, meta, x_all: dict) -> dict:
    """Per scored pixel of the keyframes `x_all` (from `keyframe_inputs`): gt, depth, flipped
    depth, sigma, flipped sigma, first-step depth and the keyframe index (all NumPy, pooled)."""
    relative = meta["optim"]["loss_error"] == "relative"
    apply = _jitted_apply(model)

    def outputs(o, step=-1, flip=False):
        dep = np.clip(np.asarray(o["depth"][step, 0, ..., 0]), *DEPTH_RANGE)
        sig = sigma_metres(np.asarray(o["log_scale"][step, 0, ..., 0]), dep, relative)
        if flip:  # back to the keyframe's orientation
            dep, sig = dep[:, ::-1], sig[:, ::-1]
        return dep, sig

    out = {k: [] for k in ("gt", "depth", "depth_flip", "sigma", "sigma_flip", "depth_0", "keyframe")}
    for i in range(len(x_all["image"])):
        x = {k: x_all[k][i:i + 1] for k in DRN_KEYS}
        plain, mirrored = apply(variables, x), apply(variables, flip_horizontally(x, np.array([True])))
        dep, sig = outputs(plain)
        dep_f, sig_f = outputs(mirrored, flip=True)
        gt = x["gt_depth"][0]
        mask = (gt > 0) & (x["tri_depth"][0, ..., 0] > 0)
        values = (gt, dep, dep_f, sig, sig_f, outputs(plain, 0)[0], np.full(mask.shape, i))
        for k, v in zip(out, values):
            out[k].append(v[mask])
    return {k: np.concatenate(v) for k, v in out.items()}


def rankings(p: dict) -> tuple[dict, float]:
    err = np.abs(p["depth"] - p["gt"])
    disagreement = np.abs(p["depth"] - p["depth_flip"])
    sigma_pair = 0.5 * (p["sigma"] + p["sigma_flip"])
    keyframes, index = np.unique(p["keyframe"], return_inverse=True)
    kf_rmse = np.sqrt(np.bincount(index, err ** 2) / np.bincount(index))[index]
    kf_sigma = np.array([np.median(p["sigma"][index == i]) for i in range(len(keyframes))])[index]
    ranks = {
        "predicted sigma": p["sigma"],
        "sigma, flip-pair mean": sigma_pair,
        "flip disagreement": disagreement,
        "sqrt(sigma^2 + disagreement^2)": np.hypot(sigma_pair, disagreement),
        "IRM change, abs(d_K - d_0)": np.abs(p["depth"] - p["depth_0"]),
        "keyframe oracle (keyframe RMSE)": kf_rmse,
        "keyframe oracle x sigma / keyframe median sigma": kf_rmse * p["sigma"] / kf_sigma,
    }
    oracle = gain_share(err, err)
    return {k: gain_share(err, r) / oracle for k, r in ranks.items()}, oracle


def _head(model) -> UncertaintyHead:
    config = CONFIGS[model.config] if isinstance(model.config, str) else model.config
    return UncertaintyHead(config.head)


def head_examples(model, variables, x: dict) -> dict:
    """What re-fitting the uncertainty head needs from one DRN batch `x` (DRN_KEYS): the head's
    input h, the depths [K+1, B, H, W, 1] (fixed), GT, and the per-keyframe log-scale shift the
    DRN adds after the head (the median scale, a global offset), out["log_scale"] - head(h)."""
    captured = {}

    def grab(next_fun, args, kwargs, context):
        if isinstance(context.module, UncertaintyHead) and context.method_name == "__call__":
            captured["h"] = args[0]
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(grab):
        out = model.apply(variables, x["image"], x["normals"], x["tri_depth"], x["confidence"])
    h = captured["h"]
    params = variables["params"]["depth_output_uncertainty"]
    u = _head(model).apply({"params": params}, h, x["image"].shape[1:3]).reshape(out["log_scale"].shape)
    return {"h": h, "shift": (out["log_scale"] - u)[:, :, :1, :1], "depth": out["depth"], "gt": x["gt_depth"]}


def refit_uncertainty_head(model, variables, examples: list[dict], steps: int, error: str,
                           learning_rate: float = 1e-3, batch_size: int = 4, seed: int = 0):
    """(variables with the uncertainty head re-fitted, losses per step): Adam with a cosine
    schedule on the Laplace refinement loss of `examples` (from `head_examples`), depth fixed."""
    head, size = _head(model), examples[0]["gt"].shape[1:3]
    params = variables["params"]["depth_output_uncertainty"]
    optimizer = optax.adam(optax.cosine_decay_schedule(learning_rate, max(steps, 1)))

    def loss(p, batch):
        total = 0.0
        for e in batch:
            u = head.apply({"params": p}, e["h"], size).reshape(e["depth"].shape) + e["shift"]
            total = total + refinement_loss(e["depth"], u, e["gt"], kind="laplace", error=error)[0]
        return total / len(batch)

    @jax.jit
    def step(p, opt_state, batch):
        value, grads = jax.value_and_grad(loss)(p, batch)
        updates, opt_state = optimizer.update(grads, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, value

    rng, opt_state, losses = np.random.default_rng(seed), optimizer.init(params), []
    for _ in range(steps):
        picked = rng.choice(len(examples), min(batch_size, len(examples)), replace=False)
        params, opt_state, value = step(params, opt_state, [examples[i] for i in picked])
        losses.append(float(value))
    new = dict(variables)
    new["params"] = {**variables["params"], "depth_output_uncertainty": params}
    return new, losses


def refit_examples(model, variables, x_all: dict) -> list[dict]:
    """`head_examples` of every keyframe of `x_all` (from `keyframe_inputs`) and of its mirror image."""
    grab = jax.jit(lambda v, x: head_examples(model, v, x))
    examples = []
    for i in range(len(x_all["image"])):
        x = {k: x_all[k][i:i + 1] for k in DRN_KEYS}
        for xx in (x, flip_horizontally(x, np.array([True]))):
            examples.append(jax.tree.map(np.asarray, grab(variables, xx)))
    return examples


def range_name(r: FrameRange) -> str:
    return f"{r.sequence}[{r.start}:{r.stop}]"
