"""The DRN's training data: triangulated keyframes of real sequences, cached, and a
deterministic, exactly resumable batch order.

An example is one keyframe: its image, normals, triangulation (from the chosen flow source)
and GT depth, as `jaxmvd.pipeline.drn_inputs` names them. Triangulations are cached on disk
keyed by sequence, calibration, frames, views, size and flow source. The batch of step s is a
pure function of (seed, s): a fresh permutation per epoch, per-example horizontal flips and,
when training on crops, per-example crop windows, so that the data position restored from a
checkpoint is just the step, and each process of a multi-host run reads its own contiguous
share of the global batch.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxmvd.data.catalog import open_named
from jaxmvd.data.keyframes import FrameRange, select_keyframes
from jaxmvd.geometry.triangulation import MIN_VIEW_HESSIAN
from jaxmvd.pipeline import keyframe_normals, triangulate_sample
from jaxmvd.pipeline.keyframe import keyframe_samples

DRN_KEYS = ("image", "normals", "tri_depth", "confidence", "gt_depth")


def _calibration(seq) -> list:
    """The intrinsics a triangulation depends on (image K and depth K of every frame)."""
    depth = seq.depth_intrinsics
    return [seq.intrinsics.tolist(), depth if depth is None or isinstance(depth, str) else depth.tolist()]


def _cache_key(**fields) -> str:
    return hashlib.sha1(json.dumps(fields, sort_keys=True, default=str).encode()).hexdigest()[:16]


def triangulated_keyframes(frames: FrameRange, *, size, policy: str, offsets, num_views: int, flow: str,
                           normals: str, cache_dir: Path | None = None, raft=None, normal_network=None,
                           progress: bool = True, scale_free: bool = False) -> dict[str, np.ndarray]:
    """Examples [N, ...] of one frame range (keys `DRN_KEYS` plus K, keyframe, views);
    `scale_free`: the triangulation's depth gate relative to each keyframe's scale."""
    seq, default_offsets = open_named(frames.sequence)
    path = seq.root
    offsets = tuple(offsets) if offsets else default_offsets
    pairs = select_keyframes(seq.cam_to_world, frames, policy, offsets, num_views, str(path))
    cache = None
    # RAFT flows depend on its weights: not cached
    if cache_dir is not None and flow in ("gt", "dis", "dis_rot"):
        key = _cache_key(path=str(Path(path).resolve()), pairs=pairs, size=tuple(size), flow=flow,
                         calibration=_calibration(seq),
                         min_view_hessian=MIN_VIEW_HESSIAN,  # a new floor may change it
                         **({"depth_gate": "relative"} if scale_free else {}))
        cache = Path(cache_dir) / f"tri_{Path(path).name}_{flow}_{key}.npz"
    cached = dict(np.load(cache)) if cache is not None and cache.is_file() else None

    out = {k: [] for k in ("image", "gt_depth", "K", "tri_depth", "residual", "sqrt_hessian")}
    samples = keyframe_samples(seq, pairs, size, flow if cached is None else None, raft, progress,
                               desc=f"{Path(path).name} {flow} triangulation")
    for i, (sample, flows, valid) in enumerate(samples):
        out["image"].append(sample["images"][0] / 255.0)
        out["gt_depth"].append(sample["gt_depth"])
        out["K"].append(sample["K"])
        if cached is None:
            tri = [np.asarray(x) for x in triangulate_sample(sample, flows, valid, scale_free)]
        else:
            tri = [cached[k][i] for k in ("tri_depth", "residual", "sqrt_hessian")]
        for k, x in zip(("tri_depth", "residual", "sqrt_hessian"), tri):
            out[k].append(x)
    arrays = {k: np.stack(v).astype(np.float32) for k, v in out.items()}
    if cache is not None and cached is None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        # Written aside and renamed: processes that share a cache (compare_irm's jobs) never read half a file.
        tmp = cache.with_name(f"{cache.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **{k: arrays[k] for k in ("tri_depth", "residual", "sqrt_hessian")})
        os.replace(tmp, cache)
    arrays["normals"] = np.asarray(_normals(normals, arrays, normal_network))
    arrays["confidence"] = np.stack([arrays.pop("residual"), arrays.pop("sqrt_hessian")], axis=-1)
    arrays["tri_depth"] = arrays["tri_depth"][..., None]
    arrays["keyframe"] = np.asarray([p[0] for p in pairs])
    # Views padded with -1 to one width, so that keyframes with fewer (the baseline policy, a
    # DeMoN pair) stack with the others; the triangulation above used only the real ones.
    width = max(num_views, len(offsets), max(len(p[1]) for p in pairs))
    arrays["views"] = np.asarray([list(p[1]) + [-1] * (width - len(p[1])) for p in pairs])
    return arrays


def _normals(source, arrays, network, chunk: int = 8):
    fn = jax.jit(lambda image, tri, K, gt: keyframe_normals(source, image, tri, K, gt, network))
    n = len(arrays["image"])
    parts = [fn(*(jnp.asarray(arrays[k][i:i + chunk]) for k in ("image", "tri_depth", "K", "gt_depth")))
             for i in range(0, n, chunk)]
    return np.concatenate([np.asarray(p) for p in parts])


def concatenate(parts: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def training_examples(ranges, d, cache_dir, progress, raft=None, normal_network=None) -> dict:
    """The triangulated keyframes (DRN inputs and GT) of frame ranges (`d`: the run's
    `DataSettings`), cached in cache_dir, once
    per offset set of `d.train_offsets` (or with `d.offsets`); "range" holds each example's
    index into `ranges`."""
    parts = []
    for i, r in enumerate(ranges):
        for offsets in d.train_offsets or (d.offsets,):
            part = triangulated_keyframes(r, size=d.size, policy=d.policy, offsets=offsets,
                                          num_views=d.num_views, flow=d.flow, normals=d.normals,
                                          cache_dir=cache_dir, raft=raft, normal_network=normal_network,
                                          progress=progress, scale_free=d.scale_free)
            part["range"] = np.full(len(part["image"]), i)
            parts.append(part)
    return concatenate(parts)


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


def crop_windows(step: int, global_batch: int, size, crop, seed: int) -> np.ndarray:
    """Top-left corners [B, 2] (row, column) of the random `crop` (h, w) windows of step `step`
    in examples of `size` (H, W): uniform, a pure function of (seed, step)."""
    rng = np.random.default_rng([seed, 2 << 30, step])
    return np.stack([rng.integers(0, size[i] - crop[i] + 1, global_batch) for i in (0, 1)], axis=-1)


def scale_factors(step: int, global_batch: int, bounds, seed: int) -> np.ndarray:
    """Each example's world scale s [B] of step `step`, log-uniform in `bounds` (lo, hi): a pure
    function of (seed, step)."""
    rng = np.random.default_rng([seed, 3 << 30, step])
    return np.exp(rng.uniform(np.log(bounds[0]), np.log(bounds[1]), global_batch))


def zoom_factors(step: int, global_batch: int, bounds, seed: int) -> np.ndarray:
    """Each example's focal-length factors [B, 2] (fy, fx) of step `step`, each log-uniform in
    `bounds` (lo, hi) and drawn independently (a zoom and an aspect change): a pure function of
    (seed, step)."""
    rng = np.random.default_rng([seed, 6 << 30, step])
    return np.exp(rng.uniform(np.log(bounds[0]), np.log(bounds[1]), (global_batch, 2)))


def zoomed_crop(example: dict, corner, crop, factors) -> dict:
    """The `crop` (h, w) window of `example` as a camera with focal lengths times `factors`
    (fy, fx) sees it: a window of (h / fy, w / fx) pixels, placed where `corner` (a `crop_windows`
    corner) lies in the examples' range of corners, resized to (h, w). The DRN sees no K, so this
    is the whole of a change of intrinsics: depths, residuals (metres) and sqrt_hessian (from
    bearings) keep their values and are resampled by nearest neighbour (no depth mixed across an
    edge, no invalid pixel blended in); the image bilinearly, the normals bilinearly and renormalised."""
    (h, w), (fy, fx) = crop, factors
    size = example["image"].shape[:2]
    win = [min(int(round(n / f)), full) for n, f, full in zip((h, w), (fy, fx), size)]
    # The corner's position in [0, size - crop], mapped onto [0, size - window].
    start = [int(round(c * (full - n) / max(full - m, 1)))
             for c, full, n, m in zip(corner, size, win, (h, w))]
    out = {}
    for key, x in example.items():
        window = x[start[0]:start[0] + win[0], start[1]:start[1] + win[1]]
        nearest = key not in ("image", "normals")
        resized = cv2.resize(np.ascontiguousarray(window, np.float32), (w, h),
                             interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)
        if key == "normals":
            norm = np.linalg.norm(resized, axis=-1, keepdims=True)
            # Guard: pixels without a normal (all zero) stay zero rather than 0 / 0.
            resized = np.where(norm > 1e-6, resized / np.maximum(norm, 1e-6), 0.0)
        out[key] = resized.reshape((h, w) + x.shape[2:]).astype(np.float32)
    return out


# Ranges of `photometric_params`: gamma (log-uniform), contrast, brightness, per-channel gain,
# Gaussian blur sigma (pixels), Gaussian noise std (images in [0, 1]); about what separates two
# RGB-D sensors' colour cameras.
PHOTOMETRIC = {"gamma": (0.8, 1.25), "contrast": (0.8, 1.2), "brightness": (0.8, 1.2), "gain": (0.9, 1.1),
               "blur": (0.0, 1.0), "noise": (0.0, 0.02)}


def photometric_params(step: int, global_batch: int, seed: int) -> np.ndarray:
    """Each example's colour change [B, 7] of step `step` (gamma, contrast, red / green / blue
    gain including the brightness, blur sigma, noise std), drawn from `PHOTOMETRIC`: a pure
    function of (seed, step)."""
    rng = np.random.default_rng([seed, 4 << 30, step])
    r = PHOTOMETRIC
    gamma = np.exp(rng.uniform(*np.log(r["gamma"]), global_batch))
    contrast = rng.uniform(*r["contrast"], global_batch)
    gains = rng.uniform(*r["brightness"], (global_batch, 1)) * rng.uniform(*r["gain"], (global_batch, 3))
    blur = rng.uniform(*r["blur"], global_batch)
    noise = rng.uniform(*r["noise"], global_batch)
    return np.concatenate([gamma[:, None], contrast[:, None], gains, blur[:, None], noise[:, None]], axis=1)


def gaussian_blur(image: np.ndarray, sigma: float, radius: int = 2) -> np.ndarray:
    """[H, W, C] blurred by a separable Gaussian of `sigma` pixels (5 taps, edges replicated)."""
    if sigma < 1e-3:  # a zero-width kernel would divide by zero
        return image
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    taps /= taps.sum()
    h, w = image.shape[:2]
    padded = np.pad(image, ((radius, radius), (0, 0), (0, 0)), mode="edge")
    image = sum(t * padded[i:i + h] for i, t in enumerate(taps))
    padded = np.pad(image, ((0, 0), (radius, radius), (0, 0)), mode="edge")
    return sum(t * padded[:, i:i + w] for i, t in enumerate(taps))


def photometric_example(example: dict, params: np.ndarray, noise_seed) -> dict:
    """The same keyframe seen by another colour camera: the image's gamma, contrast (about its
    mean), channel gains, blur and additive noise (`photometric_params`, the noise seeded by
    `noise_seed`), clipped to [0, 1]. Only the DRN's image input changes: the geometry
    (triangulation, GT) and the normals, computed from the original image, stay as they are."""
    gamma, contrast, gains, blur, noise = params[0], params[1], params[2:5], params[5], params[6]
    image = np.clip(example["image"], 0.0, 1.0) ** gamma
    image = (image - image.mean()) * contrast + image.mean()
    image = gaussian_blur(image * gains, float(blur))
    image = image + noise * np.random.default_rng(noise_seed).standard_normal(image.shape)
    return {**example, "image": np.clip(image, 0.0, 1.0).astype(np.float32)}


def scale_example(example: dict, s: float, depth_range=(0.1, 10.0)) -> dict:
    """The same keyframe in a world scaled by s (translations and depths times s): an exactly
    valid example, since multi-view geometry is scale-covariant. Flow, bearings and so the
    Hessian's square root are unchanged; the triangulated and GT depths and the residual
    (metres) scale by s. A triangulated depth that leaves `depth_range` (the triangulation's
    metric gate) becomes a pixel without triangulation, as the triangulation would have made it;
    None: the scale-free gate, which scaling cannot cross."""
    tri = example["tri_depth"] * np.float32(s)
    keep = tri > 0 if depth_range is None else (tri > depth_range[0]) & (tri < depth_range[1])
    confidence = example["confidence"] * np.asarray([s, 1.0], np.float32)
    return {**example, "tri_depth": np.where(keep, tri, 0.0).astype(np.float32),
            "confidence": np.where(keep, confidence, 0.0).astype(np.float32),
            "gt_depth": (example["gt_depth"] * np.float32(s)).astype(np.float32)}


def crop_examples(batch: dict, corners: np.ndarray, crop) -> dict:
    """Each example's `crop` (h, w) window at its corner; every key is [B, H, W, ...]. A crop
    keeps the pixels' scale and their calibration (the DRN sees no K), unlike a resize."""
    h, w = crop
    return {k: np.stack([x[i, r:r + h, c:c + w] for i, (r, c) in enumerate(corners)])
            for k, x in batch.items()}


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
    examples' `keys`), optionally with random horizontal flips and random `crop` (h, w) windows
    (DRN inputs only: every key an image-shaped [N, H, W, ...] array)."""

    def __init__(self, examples: dict, global_batch: int, seed: int, flip: bool = False,
                 process_index: int = 0, process_count: int = 1, keys=None, groups: np.ndarray | None = None,
                 crop: tuple[int, int] | None = None):
        if global_batch % process_count:
            raise ValueError(f"global batch {global_batch} does not split over {process_count} processes")
        self.examples = {k: examples[k] for k in (keys or examples)}
        self.num_examples = len(next(iter(self.examples.values())))
        self.global_batch, self.seed, self.flip = global_batch, seed, flip
        self.groups = None if groups is None else np.asarray(groups)  # balanced epochs (`epoch_order`)
        self.size = next(iter(self.examples.values())).shape[1:3]
        if crop is not None and not (0 < crop[0] <= self.size[0] and 0 < crop[1] <= self.size[1]):
            raise ValueError(f"crop {tuple(crop)} does not fit examples of {tuple(self.size)}")
        self.crop = None if crop is None or tuple(crop) == tuple(self.size) else tuple(crop)
        share = global_batch // process_count
        self.local = slice(process_index * share, (process_index + 1) * share)

    def __call__(self, step: int) -> dict:
        indices, flips = batch_indices(step, self.global_batch, self.num_examples, self.seed, self.groups)
        indices, flips = indices[self.local], flips[self.local]
        batch = {k: v[indices] for k, v in self.examples.items()}
        if self.crop is not None:
            corners = crop_windows(step, self.global_batch, self.size, self.crop, self.seed)[self.local]
            batch = crop_examples(batch, corners, self.crop)
        return flip_horizontally(batch, flips) if self.flip else batch


def DRNBatches(examples: dict, global_batch: int, seed: int, flip: bool = True, process_index: int = 0,
               process_count: int = 1, groups: np.ndarray | None = None,
               crop: tuple[int, int] | None = None) -> Batches:
    """Batches of DRN inputs (`DRN_KEYS`), flipped at random when `flip`, epochs balanced over
    `groups` when given, random `crop` (h, w) windows when given."""
    return Batches(examples, global_batch, seed, flip, process_index, process_count, DRN_KEYS, groups, crop)
