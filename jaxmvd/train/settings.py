"""Run settings from a plain dict (a config's `to_dict()`): the library never sees the config."""

from __future__ import annotations

from jaxmvd.train.data import FrameRange
from jaxmvd.train.experiment import DataSettings, ModelSettings, OptimSettings, RunSettings
from jaxmvd.train.loop import LoopSettings


def _ranges(items) -> tuple[FrameRange, ...]:
    return tuple(FrameRange(**dict(r)) for r in items)


def settings_from_dict(c: dict) -> RunSettings:
    """RunSettings of a config dict with sections data, model, optim, loop (see experiments/configs)."""
    unknown = set(c) - {"name", "seed", "data", "model", "optim", "loop", "baseline_windows", "figures"}
    if unknown:
        raise KeyError(f"unknown config entries {sorted(unknown)}")
    data = dict(c["data"])
    data["train"], data["eval"] = _ranges(data["train"]), _ranges(data["eval"])
    for key in ("size", "offsets"):
        if key in data:
            data[key] = tuple(data[key])
    optim = OptimSettings(**c.get("optim", {}))
    loop = LoopSettings(steps=optim.steps, **c.get("loop", {}))
    extra = {k: (tuple(c[k]) if k == "baseline_windows" else c[k]) for k in ("baseline_windows", "figures")
             if k in c}
    return RunSettings(DataSettings(**data), ModelSettings(**c.get("model", {})), optim, loop,
                       c.get("seed", 0), **extra)
