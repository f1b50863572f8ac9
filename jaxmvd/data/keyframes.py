"""Which frames of a sequence are keyframes: the `--keyframes` spec every command reads alike."""

from __future__ import annotations

import numpy as np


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
        return indices
    (count,) = ints([spec])
    if count is None or count < 1:
        raise ValueError(f"--keyframes {spec!r}: the count must be >= 1")
    return spread_keyframes(num_frames, count, margin)
