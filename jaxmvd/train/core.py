"""One train state and one step factory for every network (RAFT, the DRN, the normal net).

The networks differ only in their loss function (as big_vision's trainers differ by `loss_fn`):

    loss_fn(params, batch_stats, batch) -> (loss, (new_batch_stats, metrics))

`make_train_step` turns it into a jitted `(state, batch) -> (state, metrics)` step, or, with
`axis_name`, a `pmap`ped one whose gradients, loss, metrics and BatchNorm statistics are combined
across devices (the networks' BatchNorms take the same axis name, so their batch statistics
are the global batch's). A step whose loss or gradient is not finite leaves the state as it
was and reports `finite = False`; the training loop stops on it (`check_finite`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

LossFn = Callable[[Any, Any, dict], tuple[jax.Array, tuple[Any, dict]]]


@flax.struct.dataclass
class TrainState:
    """The whole training state as one pytree (what a checkpoint holds)."""

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


def create_train_state(variables, optimizer: optax.GradientTransformation) -> TrainState:
    """Step 0 of a network's variables ({"params", optional "batch_stats"})."""
    params = variables["params"]
    # Jitted: eagerly, each of its per-parameter ops is a program of its own (~1.4 s for the DRN).
    return TrainState(jnp.zeros((), jnp.int32), params, variables.get("batch_stats", {}),
                      jax.jit(optimizer.init)(params))


def variables_of(state: TrainState) -> dict:
    """The Flax variables of a train state, for `model.apply`."""
    out = {"params": state.params}
    if state.batch_stats:
        out["batch_stats"] = state.batch_stats
    return out


class NonFiniteError(FloatingPointError):
    """A train step produced a non-finite loss or gradient."""


def check_finite(metrics: dict, step: int) -> None:
    """Raise NonFiniteError naming `step` (1-based, the step that ran) when it was not finite."""
    if not bool(np.all(np.asarray(metrics["finite"]))):
        raise NonFiniteError(
            f"step {step}: non-finite loss ({np.ravel(np.asarray(metrics['loss']))[0]}) or gradient norm "
            f"({np.ravel(np.asarray(metrics['grad_norm']))[0]}); the update was not applied, and the last "
            "checkpoint is the last good state")


def loss_gradient(loss_fn: LossFn):
    """`jax.jit(jax.value_and_grad(loss_fn, has_aux=True))`: `(params, batch_stats, batch) ->
    ((loss, (batch_stats, metrics)), grads)`, the first program of a split train step. The same
    loss function (the same network and settings) traces to the same program, so another process
    that asks for this gradient reads the compiled step's program from the compilation cache."""
    return jax.jit(jax.value_and_grad(loss_fn, has_aux=True))


def _apply_gradient(optimizer: optax.GradientTransformation, state: TrainState, loss, batch_stats, metrics,
                    grads) -> tuple[TrainState, dict]:
    grad_norm = optax.tree.norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    new_state = TrainState(state.step + 1, optax.apply_updates(state.params, updates), batch_stats,
                           opt_state)
    # Guard: a non-finite step must not reach the parameters; the loop then stops on it.
    new_state = jax.tree.map(lambda new, old: jnp.where(finite, new, old), new_state, state)
    return new_state, {**metrics, "loss": loss, "grad_norm": grad_norm, "finite": finite}


def make_train_step(loss_fn: LossFn, optimizer: optax.GradientTransformation, *,
                    axis_name: str | None = None, loss_reduction: str = "mean", donate: bool = True,
                    devices=None, split: bool = False):
    """A compiled `(state, batch) -> (state, metrics)` step.

    axis_name: None for one device (`jax.jit`); else the step is `jax.pmap`ped over `devices`
    (default: all local ones) with that axis name, the state replicated and the batch split
    along a leading device axis. loss_reduction says how the local losses make the global one:
    "mean" (a loss averaged over its batch) or "sum" (a loss summed over its batch, such as the
    reference's DRN loss normalised by H W only); gradients and metrics follow the same rule, so
    a pmapped step equals a single-device step on the global batch.

    split (one device only): two programs, `loss_gradient(loss_fn)` and the optimizer update,
    instead of one. The same computation, but XLA fuses across the boundary in one program and
    not in two, so the parameters differ by float32 round-off after a step (1.5e-8 after two
    steps of the tiny DRN). Its point: the gradient program can be read back by others (the IRM
    comparison's gradient pairs) instead of compiled again.
    """
    if loss_reduction not in ("mean", "sum"):
        raise ValueError(f"loss_reduction must be 'mean' or 'sum', got {loss_reduction!r}")
    donate_argnums = (0,) if donate else ()
    if split:
        if axis_name is not None:
            raise ValueError("a split train step runs on one device (axis_name=None)")
        gradient = loss_gradient(loss_fn)
        update = jax.jit(functools.partial(_apply_gradient, optimizer), donate_argnums=donate_argnums)

        def split_step(state: TrainState, batch):
            (loss, (batch_stats, metrics)), grads = gradient(state.params, state.batch_stats, batch)
            return update(state, loss, batch_stats, metrics, grads)

        return split_step

    def step(state: TrainState, batch):
        (loss, (batch_stats, metrics)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.batch_stats, batch)
        if axis_name is not None:
            combine = jax.lax.psum if loss_reduction == "sum" else jax.lax.pmean
            loss, grads, metrics = combine((loss, grads, metrics), axis_name)
            # BatchNorm already normalised with global statistics; the running averages are
            # equal on every device up to round-off, and the mean keeps them bitwise in step.
            batch_stats = jax.lax.pmean(batch_stats, axis_name)
        return _apply_gradient(optimizer, state, loss, batch_stats, metrics, grads)

    if axis_name is None:
        return jax.jit(step, donate_argnums=donate_argnums)
    return jax.pmap(step, axis_name=axis_name, donate_argnums=donate_argnums, devices=devices)


def replicate(tree, devices=None):
    """A pytree with a leading axis of one copy per (local) device, for a pmapped step (pmap
    places copy i on device i)."""
    n = len(devices or jax.local_devices())
    return jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)).copy(), tree)


def unreplicate(tree):
    """This process's first device's copy of a replicated pytree, read from that device's shard.

    Indexing the global array instead (x[0]) runs a gather over every device for each leaf: a
    collective where the outputs span several processes, and on one host a fresh multi-device
    program per leaf shape at every checkpoint (on XLA:CPU's fake devices one of those aborted a
    test worker while the train step's collectives were in flight)."""
    def first(x):
        if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
            local = x.addressable_data(0)  # [1, ...] (a sharded leading axis) or [...] (pmap's)
            return local[0] if local.ndim == x.ndim else local
        return x[0]

    return jax.tree.map(first, tree)


def shard(batch: dict, num_devices: int) -> dict:
    """Split a batch of NumPy arrays [B, ...] into [num_devices, B / num_devices, ...]."""
    def split(x):
        if x.shape[0] % num_devices:
            raise ValueError(f"batch of {x.shape[0]} does not split over {num_devices} devices")
        return x.reshape((num_devices, x.shape[0] // num_devices) + x.shape[1:])

    return jax.tree.map(split, batch)
