"""Run settings from a plain dict (a config's `to_dict()`): the library never sees the config."""

from __future__ import annotations

from jaxmvd.train.data import FrameRange
from jaxmvd.train.experiment import DataSettings, ModelSettings, OptimSettings, RunSettings
from jaxmvd.train.flow_stage import FlowSettings
from jaxmvd.train.joint import JointSettings
from jaxmvd.train.loop import LoopSettings
from jaxmvd.train.normals import NormalSettings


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


def settings_from_dict(c: dict) -> RunSettings:
    """RunSettings of a config dict with sections data, model, optim, loop (see experiments/configs)."""
    known = {"name", "seed", "data", "model", "optim", "loop", "flow", "joint", "normal_net",
             "baseline_windows", "figures"}
    unknown = set(c) - known
    if unknown:
        raise KeyError(f"unknown config entries {sorted(unknown)}")
    data = dict(c["data"])
    data["train"], data["eval"] = parse_ranges(data["train"]), parse_ranges(data["eval"])
    if not data["train"]:
        raise ValueError("config.data.train names no frame range")
    for key in ("size", "offsets"):
        if key in data:
            data[key] = tuple(data[key])
    if "train_offsets" in data:
        data["train_offsets"] = tuple(tuple(o) for o in data["train_offsets"])
    optim = OptimSettings(**c.get("optim", {}))
    loop = LoopSettings(steps=optim.steps, **c.get("loop", {}))
    extra = {k: (tuple(c[k]) if k == "baseline_windows" else c[k]) for k in ("baseline_windows", "figures")
             if k in c}
    flow = FlowSettings(**c.get("flow", {}))
    joint = JointSettings(**c.get("joint", {}))
    normal_net = NormalSettings(**c.get("normal_net", {}))
    return RunSettings(DataSettings(**data), ModelSettings(**c.get("model", {})), optim, loop, flow, joint,
                       normal_net, c.get("seed", 0), **extra)
