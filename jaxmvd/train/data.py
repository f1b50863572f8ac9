"""The DRN's training data: triangulated keyframes of real sequences, cached, and a
deterministic, exactly resumable batch order.

An example is one keyframe: its image, normals, triangulation (from the chosen flow source)
and GT depth, as `jaxmvd.pipeline.drn_inputs` names them. Triangulations are cached on disk
keyed by sequence, calibration, frames, views, size and flow source. The batch of step s is a
pure function of (seed, s): a fresh permutation per epoch, and per-example horizontal flips, so
that the data position restored from a checkpoint is just the step, and each process of a
multi-host run reads its own contiguous share of the global batch.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxmvd.data import build_sample
from jaxmvd.data.catalog import open_named
from jaxmvd.geometry import select_frames
from jaxmvd.geometry.triangulation import MIN_VIEW_HESSIAN
from jaxmvd.pipeline import compute_flows, keyframe_normals, triangulate_sample

DRN_KEYS = ("image", "normals", "tri_depth", "confidence", "gt_depth")


@dataclass(frozen=True)
class FrameRange:
    """Keyframes of one sequence: frames [start, stop) of it (file order), every `stride`-th.

    Neighbour views are chosen inside the same range, so two ranges never share a frame."""

    sequence: str  # a catalogue name (`jaxmvd.data.catalog`) or a sequence folder
    start: int = 0
    stop: int = -1  # -1: the end of the sequence
    stride: int = 1


def select_keyframes(cam_to_world: np.ndarray, frames: FrameRange, policy: str, offsets, num_views: int,
                     name: str) -> list[tuple[int, list[int]]]:
    """(keyframe, views) pairs of a range; views from `select_frames` within the range only."""
    n = len(cam_to_world)
    stop = n if frames.stop < 0 else min(frames.stop, n)
    start = max(frames.start, 0)
    if stop - start < 2:
        raise ValueError(f"{name}: frame range [{start}, {stop}) has fewer than 2 frames")
    local = cam_to_world[start:stop]
    margin = max(abs(o) for o in offsets) if policy == "fixed" else 0
    pairs = []
    for ref in range(margin, len(local) - margin, frames.stride):
        views = select_frames(local, ref, policy, offsets, num_views)
        if views:
            pairs.append((start + ref, [start + v for v in views]))
    if not pairs:
        raise ValueError(f"{name}: no keyframe in [{start}, {stop}) has {policy} views {tuple(offsets)}")
    return pairs


def _calibration(seq) -> list:
    """The intrinsics a triangulation depends on (image K and depth K of every frame)."""
    depth = seq.depth_intrinsics
    return [seq.intrinsics.tolist(), depth if depth is None or isinstance(depth, str) else depth.tolist()]


def _cache_key(**fields) -> str:
    return hashlib.sha1(json.dumps(fields, sort_keys=True, default=str).encode()).hexdigest()[:16]


def triangulated_keyframes(frames: FrameRange, *, size, policy: str, offsets, num_views: int, flow: str,
                           normals: str, cache_dir: Path | None = None, raft=None, normal_network=None,
                           progress: bool = True) -> dict[str, np.ndarray]:
    """Examples [N, ...] of one frame range (keys `DRN_KEYS` plus K, keyframe, views)."""
    seq, default_offsets = open_named(frames.sequence)
    path = seq.root
    offsets = tuple(offsets) if offsets else default_offsets
    pairs = select_keyframes(seq.cam_to_world, frames, policy, offsets, num_views, str(path))
    cache = None
    if cache_dir is not None and flow in ("gt", "dis"):  # RAFT flows depend on its weights: not cached
        key = _cache_key(path=str(Path(path).resolve()), pairs=pairs, size=tuple(size), flow=flow,
                         calibration=_calibration(seq),
                         min_view_hessian=MIN_VIEW_HESSIAN)  # a new floor may change it
        cache = Path(cache_dir) / f"tri_{Path(path).name}_{flow}_{key}.npz"
    cached = dict(np.load(cache)) if cache is not None and cache.is_file() else None

    out = {k: [] for k in ("image", "gt_depth", "K", "tri_depth", "residual", "sqrt_hessian")}
    for i, (ref, views) in enumerate(tqdm(pairs, desc=f"{Path(path).name} {flow} triangulation",
                                          disable=not progress, leave=False)):
        sample = build_sample(seq, ref, views, size)
        out["image"].append(sample["images"][0] / 255.0)
        out["gt_depth"].append(sample["gt_depth"])
        out["K"].append(sample["K"])
        if cached is None:
            tri = triangulate_sample(sample, *compute_flows(sample, flow, raft))
            tri = [np.asarray(x) for x in tri]
        else:
            tri = [cached[k][i] for k in ("tri_depth", "residual", "sqrt_hessian")]
        for k, x in zip(("tri_depth", "residual", "sqrt_hessian"), tri):
            out[k].append(x)
    arrays = {k: np.stack(v).astype(np.float32) for k, v in out.items()}
    if cache is not None and cached is None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, **{k: arrays[k] for k in ("tri_depth", "residual", "sqrt_hessian")})
    arrays["normals"] = np.asarray(_normals(normals, arrays, normal_network))
    arrays["confidence"] = np.stack([arrays.pop("residual"), arrays.pop("sqrt_hessian")], axis=-1)
    arrays["tri_depth"] = arrays["tri_depth"][..., None]
    arrays["keyframe"] = np.asarray([p[0] for p in pairs])
    arrays["views"] = np.asarray([p[1] for p in pairs])
    return arrays


def _normals(source, arrays, network, chunk: int = 8):
    fn = jax.jit(lambda image, tri, K, gt: keyframe_normals(source, image, tri, K, gt, network))
    n = len(arrays["image"])
    parts = [fn(*(jnp.asarray(arrays[k][i:i + chunk]) for k in ("image", "tri_depth", "K", "gt_depth")))
             for i in range(0, n, chunk)]
    return np.concatenate([np.asarray(p) for p in parts])


def concatenate(parts: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def epoch_order(seed: int, epoch: int, num_examples: int, groups: np.ndarray | None = None) -> np.ndarray:
    """The example order of one epoch: a permutation of all examples, or with `groups` (one
    label per example, e.g. its training sequence) a balanced epoch: every group drawn as often
    as the largest one (smaller groups repeat, each repeat reshuffled), all of it shuffled."""
    rng = np.random.default_rng([seed, int(epoch)])
    if groups is None:
        return rng.permutation(num_examples)
    members = [np.flatnonzero(groups == g) for g in np.unique(groups)]
    size = max(len(m) for m in members)
    picks = [np.concatenate([rng.permutation(m) for _ in range(-(-size // len(m)))])[:size] for m in members]
    return rng.permutation(np.concatenate(picks))


def batch_indices(step: int, global_batch: int, num_examples: int, seed: int,
                  groups: np.ndarray | None = None):
    """(example indices [B], horizontal flips [B]) of step `step` (0-based): a pure function.
    `groups`: balance the epochs over these example labels (`epoch_order`)."""
    if groups is not None:
        groups = np.asarray(groups)
        if len(groups) != num_examples:
            raise ValueError(f"{len(groups)} group labels for {num_examples} examples")
        counts = np.unique(groups, return_counts=True)[1]
        epoch_length = len(counts) * counts.max()  # `epoch_order`'s length
    else:
        epoch_length = num_examples
    positions = step * global_batch + np.arange(global_batch)
    epochs = positions // epoch_length
    indices = np.empty(global_batch, np.int64)
    for epoch in np.unique(epochs):
        order = epoch_order(seed, int(epoch), num_examples, groups)
        sel = epochs == epoch
        indices[sel] = order[positions[sel] % epoch_length]
    flips = np.random.default_rng([seed, 1 << 30, step]).random(global_batch) < 0.5
    return indices, flips


def flip_horizontally(batch: dict, flips: np.ndarray) -> dict:
    """Mirror the flagged examples left-right; the normals' x component changes sign."""
    out = {}
    for key, x in batch.items():
        mirrored = x[:, :, ::-1]
        if key == "normals":
            mirrored = mirrored * np.asarray([-1.0, 1.0, 1.0], x.dtype)
        out[key] = np.where(flips.reshape((-1,) + (1,) * (x.ndim - 1)), mirrored, x)
    return out


class Batches:
    """`batches(step)` -> this process's share of the global batch of `step` (NumPy dict of the
    examples' `keys`), optionally with random horizontal flips (DRN inputs only)."""

    def __init__(self, examples: dict, global_batch: int, seed: int, flip: bool = False,
                 process_index: int = 0, process_count: int = 1, keys=None, groups: np.ndarray | None = None):
        if global_batch % process_count:
            raise ValueError(f"global batch {global_batch} does not split over {process_count} processes")
        self.examples = {k: examples[k] for k in (keys or examples)}
        self.num_examples = len(next(iter(self.examples.values())))
        self.global_batch, self.seed, self.flip = global_batch, seed, flip
        self.groups = None if groups is None else np.asarray(groups)  # balanced epochs (`epoch_order`)
        share = global_batch // process_count
        self.local = slice(process_index * share, (process_index + 1) * share)

    def __call__(self, step: int) -> dict:
        indices, flips = batch_indices(step, self.global_batch, self.num_examples, self.seed, self.groups)
        indices, flips = indices[self.local], flips[self.local]
        batch = {k: v[indices] for k, v in self.examples.items()}
        return flip_horizontally(batch, flips) if self.flip else batch


def DRNBatches(examples: dict, global_batch: int, seed: int, flip: bool = True, process_index: int = 0,
               process_count: int = 1, groups: np.ndarray | None = None) -> Batches:
    """Batches of DRN inputs (`DRN_KEYS`), flipped at random when `flip`, epochs balanced over
    `groups` when given."""
    return Batches(examples, global_batch, seed, flip, process_index, process_count, DRN_KEYS, groups)
