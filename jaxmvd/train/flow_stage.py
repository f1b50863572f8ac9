"""The flow stage: RAFT trained here, before the DRN sees its triangulations.

Two phases, each a `fit` of its own (checkpointed, resumable): supervised pre-training with
RAFT's sequence loss on GT flow of procedural `SyntheticSequence` scenes (exact depth and poses),
then the paper's l_o (triangulation residual at GT depth, REFERENCE §2.2) on the posed RGB-D
training keyframes. Either can start from imported weights (`init`: an orbax folder written by
`jaxmvd.models.raft.convert_pth_to_orbax`).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxmvd.data import SyntheticSequence, build_sample
from jaxmvd.data.catalog import open_named
from jaxmvd.data.keyframes import FrameRange, select_keyframes
from jaxmvd.models import RAFT, init_variables
from jaxmvd.models.raft import load_orbax_variables
from jaxmvd.pipeline import RaftFlow, gt_flows
from jaxmvd.pipeline.keyframe import keyframe_samples
from jaxmvd.train.data import Batches
from jaxmvd.train.loop import fit
from jaxmvd.train.raft import raft_loss_fn, raft_optimizer
from jaxmvd.train.settings import FlowSettings, LoopSettings


def synthetic_pairs(num_scenes: int, size, seed: int, frames: int = 6, progress: bool = True) -> dict:
    """Image pairs [N, H, W, 3] with GT flow [N, H, W, 2] and validity [N, H, W] (N = 4 per scene)."""
    out = {"image1": [], "image2": [], "flow": [], "valid": []}
    for scene in tqdm(range(num_scenes), desc="synthetic scenes", disable=not progress, leave=False):
        seq = SyntheticSequence(num_frames=frames, size=tuple(size), seed=seed * 1000 + scene)
        sample = build_sample(seq, 2, [0, 1, 3, 5], tuple(size))
        flows, valid = gt_flows(sample["gt_depth"], sample["K"], sample["rel_poses"])
        for v in range(4):
            out["image1"].append(sample["images"][0])
            out["image2"].append(sample["images"][1 + v])
            out["flow"].append(np.asarray(flows[v]))
            out["valid"].append(np.asarray(valid[v], np.float32))
    return {k: np.stack(v).astype(np.float32) for k, v in out.items()}


def posed_keyframes(ranges, *, size, policy, offsets, num_views, views: int | None, progress: bool = True,
                    desc: str = "l_o keyframes") -> dict:
    """Posed keyframes (l_o and joint examples): images [N, views+1, H, W, 3] (keyframe first),
    gt_depth, K, rel_poses. views=None keeps all num_views views; else the nearest, the first
    and the last of them, in that order (one short and one wide baseline first)."""
    out = {"images": [], "gt_depth": [], "K": [], "rel_poses": []}
    for r in ranges:
        seq, default_offsets = open_named(r.sequence)
        path = seq.root
        offsets = tuple(offsets) or default_offsets
        pairs = select_keyframes(seq.cam_to_world, r, policy, offsets, num_views, str(path))
        if views is not None:  # the nearest, the first and the last view
            pairs = [(ref, [v[len(v) // 2], v[0], v[-1]][:views]) for ref, v in pairs]
        for sample, _, _ in keyframe_samples(seq, pairs, tuple(size), progress=progress,
                                             desc=f"{path.name} {desc}"):
            for k in out:
                out[k].append(sample[k])
    return {k: np.stack(v).astype(np.float32) for k, v in out.items()}


def train_flow(workdir: Path, f: FlowSettings, train_ranges: tuple[FrameRange, ...], data, loop: LoopSettings,
               seed: int) -> RaftFlow:
    """Run the flow stage; returns the trained RAFT ready to compute flows."""
    model = RAFT(f.variant)
    h, w = data.size
    if f.init:
        variables = load_orbax_variables(f.init, f.variant)
    else:
        x = jnp.zeros((1, h, w, 3), jnp.float32)
        variables = init_variables(model, jax.random.key(seed), x, x, iters=1)
    progress = loop.progress and jax.process_index() == 0
    phases = []
    if f.synthetic_steps:
        phases.append(("flow_synthetic", "sequence", f.synthetic_steps,
                       lambda: synthetic_pairs(f.synthetic_scenes, data.size, seed, progress=progress)))
    if f.real_steps:
        phases.append(("flow", "triangulation", f.real_steps,
                       lambda: posed_keyframes(train_ranges, size=data.size, policy=data.policy,
                                               offsets=data.offsets, num_views=data.num_views, views=f.views,
                                               progress=progress)))
    for name, loss, steps, examples in phases:
        batches = Batches(examples(), f.batch_size, seed, False, jax.process_index(), jax.process_count())
        settings = loop.for_stage(steps)
        def loss_fn_for(axis, loss=loss):
            return raft_loss_fn(model.clone(axis_name=axis), loss, f.iters)

        variables, _ = fit(name, loss_fn_for, raft_optimizer(f.learning_rate, steps), variables, batches,
                           workdir, settings, loss_reduction="mean" if loss == "sequence" else "sum",
                           meta={"variant": f.variant})
    return RaftFlow(model, variables, f.eval_iters)


def flow_checkpoint(workdir: Path) -> Path | None:
    """The checkpoint folder of the last flow phase that ran in WORKDIR, if any."""
    for name in ("checkpoints_flow", "checkpoints_flow_synthetic"):
        if (Path(workdir) / name).is_dir():
            return Path(workdir) / name
    return None
