"""Training the small RGB -> normal network on normals of ground-truth depth."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from jaxmvd.geometry import normals_from_depth
from jaxmvd.models.normal_net import NormalNet, angular_error_deg, normal_loss


@flax.struct.dataclass
class NormalTrainState:
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


def init_normal_state(model: NormalNet, optimizer, image_shape, seed: int = 0) -> NormalTrainState:
    variables = model.init(jax.random.key(seed), jnp.zeros(image_shape, jnp.float32))
    params = variables["params"]
    return NormalTrainState(jnp.zeros((), jnp.int32), params, variables["batch_stats"],
                            optimizer.init(params))


def make_normal_train_step(model: NormalNet, optimizer):
    """Jitted `(state, images [B,H,W,3] in [0,1], target normals [B,H,W,3]) -> (state, loss)`."""

    def loss_fn(params, batch_stats, images, target):
        pred, updates = model.apply({"params": params, "batch_stats": batch_stats}, images, train=True,
                                    mutable=["batch_stats"])
        return normal_loss(pred, target), updates["batch_stats"]

    @jax.jit
    def step(state: NormalTrainState, images, target):
        (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.batch_stats, images, target)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return NormalTrainState(state.step + 1, params, batch_stats, opt_state), loss

    return step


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
    state = init_normal_state(model, optimizer, (batch_size,) + images.shape[1:], seed)
    step = make_normal_train_step(model, optimizer)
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
        state, loss = step(state, jnp.asarray(x), jnp.asarray(t))
        losses.append(float(loss))
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
    return model, {"params": state.params, "batch_stats": state.batch_stats}, losses


def evaluate_normals(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Mean and median angular error (degrees) and % of pixels within 11.25/22.5/30 degrees."""
    err = np.asarray(angular_error_deg(jnp.asarray(pred), jnp.asarray(target)))
    err = err[np.isfinite(err)]
    if err.size == 0:
        raise ValueError("no pixel has a target normal")
    return {"mean": float(err.mean()), "median": float(np.median(err)),
            **{f"<{t}": float(100 * np.mean(err < t)) for t in (11.25, 22.5, 30.0)}}


__all__ = ["NormalTrainState", "evaluate_normals", "init_normal_state", "make_normal_train_step",
           "normal_targets", "train_normal_net"]
