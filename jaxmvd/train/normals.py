"""Training the small RGB -> normal network on normals of ground-truth depth.

`train_normal_stage` is the `normals` stage of a training run (config.normal_net, used when
config.data.normals is "network"): the same train core and loop as every stage (checkpointed
in WORKDIR/checkpoints_normals, resumable, pmap), on every frame of the training ranges, with
random horizontal flips. `train_normal_net` is the plain in-memory loop of
experiments/train_normals.py.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from jaxmvd.data.catalog import open_named
from jaxmvd.data.sample import prepare_frame
from jaxmvd.geometry import normals_from_depth
from jaxmvd.models import init_variables
from jaxmvd.models.normal_net import NormalNet, angular_error_deg, normal_loss
from jaxmvd.train.core import check_finite, create_train_state, make_train_step, variables_of
from jaxmvd.train.data import Batches
from jaxmvd.train.loop import fit
from jaxmvd.train.settings import LoopSettings, NormalSettings

STAGE = "normals"


def normal_loss_fn(model: NormalNet):
    """The normal net's `loss_fn(params, batch_stats, batch)`: batch image [B, H, W, 3] in
    [0, 1], normals [B, H, W, 3] (targets, 0 where undefined)."""

    def loss_fn(params, batch_stats, batch):
        pred, updates = model.apply({"params": params, "batch_stats": batch_stats}, batch["image"],
                                    train=True, mutable=["batch_stats"])
        return normal_loss(pred, batch["normals"]), (updates["batch_stats"], {})

    return loss_fn


def normal_targets(depth: np.ndarray, K: np.ndarray, step: int = 3) -> np.ndarray:
    """Training targets: normals of GT depth over a +-3 px stencil (zero where undefined); 1-px
    differences of quantised sensor depth give striped normals."""
    return np.asarray(normals_from_depth(jnp.asarray(depth, jnp.float32), jnp.asarray(K, jnp.float32),
                                         step))


def train_normal_net(images: np.ndarray, targets: np.ndarray, steps: int = 300, batch_size: int = 4,
                     learning_rate: float = 1e-3, seed: int = 0, model: NormalNet | None = None,
                     flip: bool = True, progress: bool = True):
    """Train on images [N, H, W, 3] in [0, 1] and target normals [N, H, W, 3].

    Augmentation: random horizontal flips (x component of the normal negated). Returns
    (model, variables, losses)."""
    model = model or NormalNet()
    schedule = optax.cosine_decay_schedule(learning_rate, steps)
    optimizer = optax.adam(schedule)
    # Jitted: run eagerly, init would compile each of its ops on its own.
    x = jnp.zeros((batch_size,) + images.shape[1:], jnp.float32)
    variables = jax.jit(model.init)(jax.random.key(seed), x)
    state = create_train_state(variables, optimizer)
    step = make_train_step(normal_loss_fn(model), optimizer)
    rng = np.random.default_rng(seed)
    losses = []
    bar = tqdm(range(steps), desc="normal net", disable=not progress)
    for _ in bar:
        idx = rng.choice(len(images), batch_size, replace=len(images) < batch_size)
        x, t = images[idx], targets[idx]
        if flip:
            f = rng.uniform(size=batch_size) < 0.5
            x = np.where(f[:, None, None, None], x[:, :, ::-1], x)
            t = np.where(f[:, None, None, None], t[:, :, ::-1] * np.array([-1.0, 1.0, 1.0], np.float32), t)
        state, metrics = step(state, {"image": jnp.asarray(x), "normals": jnp.asarray(t)})
        check_finite(metrics, len(losses) + 1)
        losses.append(float(metrics["loss"]))
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
    return model, variables_of(state), losses


def evaluate_normals(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Mean and median angular error (degrees) and % of pixels within 11.25/22.5/30 degrees."""
    err = np.asarray(angular_error_deg(jnp.asarray(pred), jnp.asarray(target)))
    err = err[np.isfinite(err)]
    if err.size == 0:
        raise ValueError("no pixel has a target normal")
    return {"mean": float(err.mean()), "median": float(np.median(err)),
            **{f"<{t}": float(100 * np.mean(err < t)) for t in (11.25, 22.5, 30.0)}}


def normal_examples(ranges, size, progress: bool = True) -> dict[str, np.ndarray]:
    """image [N, H, W, 3] in [0, 1] and target normals (of GT depth) of every frame of the ranges."""
    images, targets = [], []
    for r in ranges:
        seq, _ = open_named(r.sequence)
        path = seq.root
        stop = len(seq) if r.stop < 0 else min(r.stop, len(seq))
        for i in tqdm(range(max(r.start, 0), stop, r.stride), desc=f"{Path(path).name} normal targets",
                      disable=not progress, leave=False):
            image, K, depth = prepare_frame(seq[i], tuple(size))
            if depth is None:
                raise ValueError(f"{path}: frame {i} has no depth; the normal net trains on GT-depth normals")
            images.append(image / 255.0)
            targets.append(normal_targets(depth, K))
    return {"image": np.stack(images).astype(np.float32), "normals": np.stack(targets).astype(np.float32)}


def train_normal_stage(workdir: Path, n: NormalSettings, ranges, size, loop: LoopSettings, seed: int,
                       progress: bool = True) -> tuple[NormalNet, dict]:
    """The normals stage of a run: (model, variables) after n.steps steps (resumed if checkpointed)."""
    h, w = size
    if h % 16 or w % 16:
        raise ValueError(f"the normal net needs a size divisible by 16, got {h}x{w}")
    examples = normal_examples(ranges, size, progress)
    model = NormalNet()
    variables = init_variables(model, jax.random.key(seed), jnp.zeros((1, h, w, 3), jnp.float32))
    batches = Batches(examples, n.batch_size, seed, True, jax.process_index(), jax.process_count())
    optimizer = optax.adam(optax.cosine_decay_schedule(n.learning_rate, max(n.steps, 1)))
    settings = loop.for_stage(n.steps)
    variables, _ = fit(STAGE, lambda axis: normal_loss_fn(model.clone(axis_name=axis)), optimizer, variables,
                       batches, workdir, settings, loss_reduction="mean", meta={"widths": list(model.widths)})
    return model, variables


__all__ = ["NormalSettings", "evaluate_normals", "normal_examples", "normal_loss_fn",
           "normal_targets", "train_normal_net", "train_normal_stage"]
