"""The DRN's input pipeline: a grain DataLoader over a prepared cache (`jaxmvd.train.prepare`).

Records are read from the cache's array_record shards as they are needed, so a run's memory
does not grow with the dataset. The order is the step-indexed one of `jaxmvd.train.data`,
used as the loader's index sampler: the record of global position g is a pure function of
(seed, g) (an epoch's permutation, optionally balanced over ranges, and each example's flip and
crop window), so batches equal those of `Batches` on the same examples, exactly. Under
`ShardByJaxProcess` each process reads its own contiguous share of every global batch. The
loader's iterator state goes into every checkpoint (`fit` saves `get_state()`), and a resumed
run continues from it: the batches an uninterrupted run would have seen, mid-epoch too.
"""

from __future__ import annotations

import functools
import hashlib

import grain.python as grain
import numpy as np

from jaxmvd.pipeline import DEPTH_RANGE
from jaxmvd.train.data import (
    DRN_KEYS,
    batch_indices,
    crop_windows,
    photometric_example,
    photometric_params,
    scale_example,
    scale_factors,
    zoom_factors,
    zoomed_crop,
)
from jaxmvd.train.prepare import PreparedCache


class StepOrderSource(grain.RandomAccessDataSource):
    """Global position g -> the example, its flip and crop window of the step-indexed order.

    Positions are laid out as grain's DataLoader hands them to processes: process s of P reads
    g = k * P + s (k = 0, 1, ...), its k-th record; step k // share, slot s * share + k % share
    of that step's global batch."""

    def __init__(self, cache: PreparedCache, global_batch: int, steps: int, seed: int, flip: bool,
                 crop: tuple[int, int] | None, groups: np.ndarray | None, process_count: int,
                 scale: tuple[float, float] | None = None, photometric: bool = False,
                 zoom: tuple[float, float] | None = None):
        if global_batch % process_count:
            raise ValueError(f"global batch {global_batch} does not split over {process_count} processes")
        self.cache, self.global_batch, self.steps, self.seed = cache, global_batch, steps, seed
        self.flip, self.groups, self.process_count = flip, groups, process_count
        self.share = global_batch // process_count
        self.num_examples = len(cache)
        size = tuple(cache.manifest["size"])
        if crop is not None and not (0 < crop[0] <= size[0] and 0 < crop[1] <= size[1]):
            raise ValueError(f"crop {tuple(crop)} does not fit examples of {size}")
        self.size = size
        self.crop = None if crop is None or tuple(crop) == size else tuple(crop)
        self.scale = None if not scale else (float(scale[0]), float(scale[1]))
        self.photometric = bool(photometric)
        self.zoom = None if not zoom else (float(zoom[0]), float(zoom[1]))
        if self.zoom and self.crop is None:
            raise ValueError("the zoom augmentation resizes crop windows: it needs a crop smaller than "
                             "the examples")

    def __len__(self) -> int:
        return self.steps * self.global_batch

    def __repr__(self) -> str:
        # grain checks a restored iterator state against repr(source): everything the order depends on.
        groups = (None if self.groups is None
                  else hashlib.sha1(np.asarray(self.groups).tobytes()).hexdigest()[:12])
        return (f"StepOrderSource({self.cache.directory.name}, examples={self.num_examples}, "
                f"global_batch={self.global_batch}, steps={self.steps}, seed={self.seed}, flip={self.flip}, "
                f"crop={self.crop}, groups={groups}, processes={self.process_count}, scale={self.scale}"
                # Named only when on, so that runs from before it existed resume.
                + (", photometric=True" if self.photometric else "")
                + (f", zoom={self.zoom}" if self.zoom else "") + ")")

    @functools.lru_cache(maxsize=8)  # noqa: B019 (one source per run; a step's records come together)
    def _step(self, step: int):
        indices, flips = batch_indices(step, self.global_batch, self.num_examples, self.seed, self.groups)
        corners = (crop_windows(step, self.global_batch, self.size, self.crop, self.seed)
                   if self.crop is not None else None)
        scales = (scale_factors(step, self.global_batch, self.scale, self.seed)
                  if self.scale is not None else None)
        colours = photometric_params(step, self.global_batch, self.seed) if self.photometric else None
        zooms = zoom_factors(step, self.global_batch, self.zoom, self.seed) if self.zoom else None
        return indices, flips, corners, scales, colours, zooms

    def __getitem__(self, g: int) -> dict:
        k, process = divmod(int(g), self.process_count)
        step, j = divmod(k, self.share)
        slot = process * self.share + j
        indices, flips, corners, scales, colours, zooms = self._step(step)
        example = self.cache[int(indices[slot])]
        return {"example": {key: example[key] for key in DRN_KEYS},
                "flip": bool(self.flip and flips[slot]),
                "corner": None if corners is None else tuple(int(c) for c in corners[slot]),
                "scale": None if scales is None else float(scales[slot]),
                "colour": None if colours is None else (colours[slot], (self.seed, 5 << 30, step, slot)),
                "zoom": None if zooms is None else tuple(float(z) for z in zooms[slot])}


class Augment(grain.MapTransform):
    """The crop window (seen through the record's zoom, `zoomed_crop`, if any), then the
    horizontal flip, that the source chose for this record (as `crop_examples` and
    `flip_horizontally` do to a batch), then its world scale (`scale_example`) and its colour
    change (`photometric_example`), if any."""

    def __init__(self, crop: tuple[int, int] | None, depth_range=DEPTH_RANGE):
        self.crop = crop
        self.depth_range = depth_range  # the cache's metric gate; None: its scale-free one

    def map(self, record: dict) -> dict:
        x = record["example"]
        if record.get("zoom") is not None:
            x = zoomed_crop(x, record["corner"], self.crop, record["zoom"])
        elif record["corner"] is not None:
            (r, c), (h, w) = record["corner"], self.crop
            x = {k: v[r:r + h, c:c + w] for k, v in x.items()}
        if record["flip"]:
            x = {k: v[:, ::-1] * (np.asarray([-1.0, 1.0, 1.0], v.dtype) if k == "normals" else 1)
                 for k, v in x.items()}
            x = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in x.items()}
        if record.get("scale") is not None:
            x = scale_example(x, record["scale"], self.depth_range)
        if record.get("colour") is not None:
            x = photometric_example(x, *record["colour"])
        return x


class GrainBatches:
    """`batches(step)` -> this process's share of step's global batch, for `fit`, from a grain
    DataLoader; `get_state()` / `set_state()` are the loader iterator's (saved with checkpoints).
    Steps are read in order; the last batch is kept (a multi-host run compiles on step 0 first)."""

    def __init__(self, cache: PreparedCache, global_batch: int, steps: int, seed: int, flip: bool = True,
                 crop: tuple[int, int] | None = None, groups: np.ndarray | None = None,
                 process_index: int | None = None, process_count: int | None = None, workers: int = 0,
                 scale: tuple[float, float] | None = None, photometric: bool = False,
                 zoom: tuple[float, float] | None = None):
        # Default: this JAX process's share (grain's ShardByJaxProcess); explicit for tests.
        shard = (grain.ShardByJaxProcess(drop_remainder=True) if process_index is None
                 else grain.ShardOptions(process_index, process_count or 1, drop_remainder=True))
        self.source = StepOrderSource(cache, global_batch, steps, seed, flip, crop, groups, shard.shard_count,
                                      scale, photometric, zoom)
        self.loader = grain.DataLoader(
            data_source=self.source,
            sampler=grain.SequentialSampler(len(self.source), grain.NoSharding()),
            operations=[Augment(self.source.crop, None if cache.manifest.get("depth_gate") else DEPTH_RANGE),
                        grain.Batch(self.source.share, drop_remainder=True)],
            worker_count=workers,
            shard_options=shard,
        )
        self._iterator = iter(self.loader)
        self._next_step = 0
        self._last: tuple[int, dict] | None = None

    def get_state(self) -> str:
        state = self._iterator.get_state()
        return state.decode() if isinstance(state, bytes) else state

    def set_state(self, state: str, step: int) -> None:
        """Continue from a saved iterator state, taken after `step` steps."""
        self._iterator.set_state(state.encode() if isinstance(state, str) else state)
        self._next_step, self._last = step, None

    def __call__(self, step: int) -> dict:
        if self._last is not None and self._last[0] == step:
            return self._last[1]
        if step != self._next_step:
            raise ValueError(f"batches are read in order: step {step} asked for, {self._next_step} next")
        batch = next(self._iterator)
        self._next_step, self._last = step + 1, (step, batch)
        return batch


def cache_groups(cache: PreparedCache) -> np.ndarray:
    """Each example's training range (for epochs balanced over ranges), from the index alone."""
    return np.concatenate([np.full(e["examples"], e["range"]) for e in cache.entries])
