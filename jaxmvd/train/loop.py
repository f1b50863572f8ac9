"""The training loop shared by every stage: resume, step, log, checkpoint, stop on non-finite.

Data parallel over this process's devices with `jax.pmap` (more than one device, or several
processes after `jax.distributed.initialize()`), else one jitted step. `batches(step)` gives
this process's share of the global batch of `step` as NumPy arrays; it must be a pure function
of the step, so that resuming from a checkpoint at step n continues with exactly the batches an
uninterrupted run would have seen.
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import optax
from orbax.checkpoint import multihost
from tqdm.auto import tqdm

from jaxmvd.checkpoint import Checkpointer
from jaxmvd.train.core import (
    check_finite,
    create_train_state,
    make_train_step,
    replicate,
    shard,
    unreplicate,
    variables_of,
)
from jaxmvd.train.logging import MetricsLog, loss_curve, read_metrics
from jaxmvd.train.settings import LoopSettings

AXIS = "batch"
_BARRIERS = itertools.count()  # barrier keys must be unique per process and run


def _compile_then_meet(step_fn, state, batch, devices, name: str):
    """Multi-host: compile the pmapped step, then wait for every process at a coordination-service
    barrier. Gloo builds its communicator at the first collective (orbax's directory sync, then
    the step) and gives up after a fixed 30 s, so processes whose compiles end far apart (unequal
    load) must meet first; this barrier waits up to 30 min. Returns the compiled step, called
    like the pmapped one (process-local inputs become the global arrays it was compiled for)."""
    compiled = step_fn.lower(replicate(jax.device_get(state), devices), shard(batch, len(devices))).compile()
    multihost.get_barrier_sync_fn()(key=f"jaxmvd_fit_{name}_{next(_BARRIERS)}", timeout_ms=30 * 60 * 1000)
    shardings = compiled.input_shardings[0]

    def to_global(x, sharding):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return x  # an output of the step: already global
        return jax.make_array_from_process_local_data(sharding, np.asarray(x))

    return lambda *args: compiled(*jax.tree.map(to_global, args, tuple(shardings)))


def fit(name: str, loss_fn_for: Callable[[str | None], Callable], optimizer: optax.GradientTransformation,
        variables: dict, batches: Callable[[int], dict], workdir: Path, settings: LoopSettings, *,
        loss_reduction: str, meta: dict | None = None,
        checkpoint_dir: Path | None = None, loss_figure: bool = True) -> tuple[dict, list[dict]]:
    """Train `variables` for settings.steps steps; returns (final variables, metric records).

    loss_fn_for(axis_name) makes the loss function, its networks' BatchNorms synchronised over
    `axis_name` (None on one device).

    Checkpoints go to `checkpoint_dir` (default WORKDIR/checkpoints_NAME), metrics to
    WORKDIR/metrics.jsonl (lines with stage = NAME), TensorBoard events to WORKDIR/tensorboard/NAME
    and the loss curve to WORKDIR/loss_NAME.png (unless not `loss_figure`).
    """
    workdir = Path(workdir)
    lead = jax.process_index() == 0
    devices = jax.local_devices()
    if settings.num_devices and jax.process_count() > 1:
        raise ValueError("num_devices selects devices of a single process; multi-host runs use them all")
    devices = devices[: settings.num_devices] if settings.num_devices else devices
    parallel = len(devices) > 1 or jax.process_count() > 1
    axis = AXIS if parallel else None
    # pmap over every device of every process by default (devices=None); a subset only on one host.
    step_fn = make_train_step(loss_fn_for(axis), optimizer, axis_name=axis, loss_reduction=loss_reduction,
                              devices=devices if parallel and settings.num_devices else None,
                              split=settings.split_step and not parallel)

    state = create_train_state(variables, optimizer)
    if jax.process_count() > 1:
        step_fn = _compile_then_meet(step_fn, state, batches(0), devices, name)
    ckpt = Checkpointer(checkpoint_dir or workdir / f"checkpoints_{name}", settings.keep_checkpoints)
    start = 0
    restored = ckpt.restore(state)
    if restored is not None:
        state, saved_meta = restored
        start = int(state.step)
        if start > settings.steps:
            raise ValueError(f"{ckpt.directory} holds step {start}, past the {settings.steps} steps "
                             "asked for: use another workdir or more steps")
        if saved_meta.get("data_position") != start:
            raise RuntimeError(f"{ckpt.directory}: checkpoint {start} has data position "
                               f"{saved_meta.get('data_position')}")
        if hasattr(batches, "set_state"):  # an input pipeline with iterator state (GrainBatches)
            if "data_state" not in saved_meta:
                raise RuntimeError(f"{ckpt.directory}: checkpoint {start} holds no input-pipeline state")
            batches.set_state(saved_meta["data_state"], start)
        if lead:
            print(f"[{name}] resumed from step {start} ({ckpt.directory})")
    metrics_path = workdir / "metrics.jsonl"
    log = MetricsLog(metrics_path, workdir / "tensorboard" / name, stage=name, resume_step=start,
                     enabled=lead)
    meta = dict(meta or {})

    def save(step: int, state):
        # The input pipeline's iterator state goes with the train state: a resumed run reads on
        # from exactly there.
        data = {"data_state": batches.get_state()} if hasattr(batches, "get_state") else {}
        ckpt.save(step, unreplicate(state) if parallel else state, {**meta, "data_position": step, **data})

    state = replicate(jax.device_get(state), devices) if parallel else jax.device_put(state, devices[0])
    bar = tqdm(range(start, settings.steps), initial=start, total=settings.steps, desc=name,
               disable=not (settings.progress and lead), dynamic_ncols=True)
    tic = time.perf_counter()
    try:
        for step in bar:
            batch = batches(step)
            if step + 1 == settings.nan_at_step:
                batch = {k: v * np.float32("nan") if v.dtype.kind == "f" else v for k, v in batch.items()}
            state, metrics = step_fn(state, shard(batch, len(devices)) if parallel else batch)
            metrics = jax.device_get(unreplicate(metrics) if parallel else metrics)
            check_finite(metrics, step + 1)
            toc = time.perf_counter()
            scalars = {"loss": metrics["loss"], "grad_norm": metrics["grad_norm"], "step_time_s": toc - tic}
            for i, v in enumerate(np.ravel(metrics.get("loss_per_iteration", []))):
                scalars[f"loss_k{i}"] = v
            # A loss function's other scalar metrics (e.g. the joint stage's two terms).
            scalars.update({k: v for k, v in metrics.items()
                            if k not in ("loss", "grad_norm", "finite") and np.ndim(v) == 0})
            log.write(step + 1, scalars)
            bar.set_postfix(loss=f"{float(metrics['loss']):.4f}")
            tic = toc
            if step + 1 == settings.kill_at_step:
                os._exit(3)  # as if killed: no cleanup, no final checkpoint
            if (step + 1) % settings.checkpoint_every == 0 or step + 1 == settings.steps:
                save(step + 1, state)
    finally:
        bar.close()
        log.close()
    if ckpt.latest_step() != settings.steps:  # settings.steps = 0: the initial state
        save(settings.steps, state)
    ckpt.close()
    final = unreplicate(state) if parallel else state
    records = [r for r in read_metrics(metrics_path) if r.get("stage") == name]
    if lead and records and loss_figure:
        loss_curve(records, workdir / f"loss_{name}.png", f"{name} training loss")
    return jax.device_get(variables_of(final)), records
