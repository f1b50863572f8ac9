"""Which frames of a sequence are keyframes: frame ranges (`SEQ:START:STOP[:STRIDE]` in configs)
with their views, and the `--keyframes` spec every command reads alike."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from jaxmvd.geometry import select_frames
from jaxmvd.geometry.frames import BASELINE_RATIO


@dataclass(frozen=True)
class FrameRange:
    """Keyframes of one sequence: frames [start, stop) of it (file order), every `stride`-th.

    Neighbour views are chosen inside the same range, so two ranges never share a frame."""

    sequence: str  # a catalogue name (`jaxmvd.data.catalog`) or a sequence folder
    start: int = 0
    stop: int = -1  # -1: the end of the sequence
    stride: int = 1


def select_keyframes(cam_to_world: np.ndarray, frames: FrameRange, policy: str, offsets, num_views: int,
                     name: str, scene_depth: float | None = None,
                     ratio: float = BASELINE_RATIO) -> list[tuple[int, list[int]]]:
    """(keyframe, views) pairs of a range; views from `select_frames` within the range only
    (`scene_depth`, `ratio`: the `baseline` policy's)."""
    n = len(cam_to_world)
    stop = n if frames.stop < 0 else min(frames.stop, n)
    start = max(frames.start, 0)
    if stop - start < 2:
        raise ValueError(f"{name}: frame range [{start}, {stop}) has fewer than 2 frames")
    local = cam_to_world[start:stop]
    margin = max(abs(o) for o in offsets) if policy == "fixed" else 0
    if len(local) <= min(num_views + 1, 2 * margin):
        # Too short for the offsets, a group of views (DeMoN's pairs): each frame a keyframe, the
        # others its views, as DeMoN's benchmark uses them.
        frames_ = range(start, stop)
        return [(k, [v for v in frames_ if v != k]) for k in frames_]
    pairs = []
    for ref in range(margin, len(local) - margin, frames.stride):
        views = select_frames(local, ref, policy, offsets, num_views, scene_depth=scene_depth, ratio=ratio)
        if views:
            pairs.append((start + ref, [start + v for v in views]))
    if not pairs:
        raise ValueError(f"{name}: no keyframe in [{start}, {stop}) has {policy} views {tuple(offsets)}")
    return pairs


def parse_ranges(spec: str) -> tuple[FrameRange, ...]:
    """Frame ranges from "SEQ[:START[:STOP[:STRIDE]]],..." (a catalogue name or a folder per
    range; STOP -1 = the end), e.g. "hololens_dvmvs:0:150,7scenes_redkitchen:0:400"; "" = none."""
    out = []
    for item in filter(None, (x.strip() for x in spec.split(","))):
        name, *numbers = item.split(":")
        if len(numbers) > 3 or not all(n.lstrip("-").isdigit() for n in numbers):
            raise ValueError(f"frame range {item!r} is not SEQ[:START[:STOP[:STRIDE]]]")
        out.append(FrameRange(name, *map(int, numbers)))
    return tuple(out)


def spread_keyframes(num_frames: int, count: int, margin: int) -> list[int]:
    """`count` keyframes evenly over [margin, num_frames - 1 - margin]."""
    lo, hi = margin, num_frames - 1 - margin
    if hi < lo:
        raise ValueError(f"a sequence of {num_frames} frames has no keyframe {margin} frames from both ends")
    return sorted({int(round(x)) for x in np.linspace(lo, hi, count)})


KEYFRAMES_HELP = ("a count spread over the sequence (12), a range START:STOP[:STRIDE] (::5 = every 5th "
                  "frame; empty parts: the sequence's ends), or a list 10,20,30 (one keyframe: 152,)")


def parse_keyframes(spec: str, num_frames: int, margin: int = 0) -> list[int]:
    """Keyframe indices from a `--keyframes` spec, read alike by every command: "N" = N keyframes
    spread evenly, "START:STOP[:STRIDE]" a range, "a,b,c" a list ("152," is keyframe 152 alone,
    "152" would be 152 keyframes). Counts and ranges keep `margin` frames from both ends (the
    fixed policy's views); listed keyframes must lie in the sequence."""
    spec = str(spec).strip()
    form = f"--keyframes {spec!r} is not a count N, a range START:STOP[:STRIDE] or a list a,b,c"

    def ints(parts):
        try:
            return [int(x) if x.strip() else None for x in parts]
        except ValueError:
            raise ValueError(form) from None

    if ":" in spec:
        parts = spec.split(":")
        if len(parts) > 3:
            raise ValueError(form)
        start, stop, stride = ints(parts + [""] * (3 - len(parts)))
        if stride is not None and stride < 1:
            raise ValueError(f"--keyframes {spec}: the stride must be >= 1")
        stop = num_frames if stop is None else stop
        indices = list(range(max(start or 0, margin), min(stop, num_frames - margin), stride or 1))
        if not indices:
            raise ValueError(f"--keyframes {spec}: no keyframe in the range (a sequence of {num_frames} "
                             f"frames, {margin} kept from both ends)")
        return indices
    if "," in spec:
        indices = [k for k in ints(spec.split(",")) if k is not None]
        bad = [k for k in indices if not 0 <= k < num_frames]
        if not indices:
            raise ValueError(f"--keyframes {spec!r} lists no keyframe")
        if bad:
            raise ValueError(f"--keyframes {spec}: keyframe(s) {bad} outside the sequence's "
                             f"{num_frames} frames")
        repeated = sorted({k for k in indices if indices.count(k) > 1})
        if repeated:  # one keyframe is one set of outputs: predicted (and scored) once
            warnings.warn(f"--keyframes {spec}: keyframe(s) {repeated} listed more than once; each is "
                          "used once", stacklevel=2)
            indices = list(dict.fromkeys(indices))
        return indices
    (count,) = ints([spec])
    if count is None or count < 1:
        raise ValueError(f"--keyframes {spec!r}: the count must be >= 1")
    return spread_keyframes(num_frames, count, margin)
