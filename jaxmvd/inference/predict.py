"""Depth and uncertainty for every keyframe of a posed sequence, written as files (`jaxmvd predict`).

    OUT/depth/NAME.png        refined depth, uint16 millimetres (0 = none)
    OUT/depth/NAME.npy        refined depth, float32 metres
    OUT/uncertainty/NAME.npy  predicted Laplace scale sigma, float32 metres
    OUT/uncertainty/NAME.png  sigma as a colour map (0 .. max_sigma, or 0 .. 0.5 m)
    OUT/panels/NAME.png       RGB, normals, triangulated, refined, (GT), sigma, (|error|)
    OUT/frames/NAME.json      the keyframe's views, timings, coverage (written last: "done")
    OUT/points.ply            all keyframes fused (binary PLY, colour, sigma), pixels with
                              sigma > max_sigma dropped
    OUT/summary.json          frames, settings, timings per stage, coverage (and metrics vs GT)

A run interrupted part-way keeps the keyframes it finished; the same command skips them.
"""

from __future__ import annotations

import hashlib
import json
import signal
import statistics
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from jaxmvd.data import build_sample, prepare_frame
from jaxmvd.data.keyframes import parse_keyframes
from jaxmvd.evaluation.report import colour_ranges
from jaxmvd.geometry import select_frames
from jaxmvd.geometry.frames import BASELINE_RATIO
from jaxmvd.inference import outputs
from jaxmvd.inference.load import Member
from jaxmvd.metrics import depth_metrics
from jaxmvd.pipeline import compute_flows
from jaxmvd.pipeline.keyframe import (
    STEP_KEYS,
    ensemble_outputs,
    make_keyframe_predictor,
    pad_views,
    sigma_metres,
)
from jaxmvd.pipeline.views import MIN_PARALLAX_RATIO, parallax_views, scene_depth_or_none


@dataclass
class PredictSettings:
    keyframes: str | None = None  # a `parse_keyframes` spec ("12", "::5", "10,20,30"); None = every 5th
    policy: str = "fixed"
    offsets: tuple[int, ...] = (-2, -1, 1, 2)
    scene_depth: float | None = None  # the `baseline` policy's (`jaxmvd.pipeline.views.scene_depth`)
    baseline_ratio: float = BASELINE_RATIO  # the `baseline` policy's target baseline / scene depth
    num_views: int = 4
    size: tuple[int, int] = (240, 320)
    flow: str = "dis"
    max_sigma: float | None = None
    calibrated: bool = True  # sigma with the checkpoints' post-hoc scale (False: --no-calibration)
    keep_triangulation: tuple = ()  # each checkpoint's triangulation gate (0: off)
    triangulation_sigma: tuple = ()  # each checkpoint's weight of the triangulation's error in sigma
    panels: bool = True
    extra: dict = field(default_factory=dict)  # recorded only (checkpoint, pose convention, ...)


def _digest(*parts) -> str:
    """A short hash of arrays, strings and JSON-able values."""
    h = hashlib.sha1()
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(str((part.shape, part.dtype)).encode())
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(json.dumps(part, sort_keys=True, default=str).encode())
    return h.hexdigest()[:12]


def weights_digest(variables) -> str:
    """A short hash of a pytree of arrays (a checkpoint's weights)."""
    leaves, tree = jax.tree.flatten(variables)
    return _digest(str(tree), *(np.asarray(x) for x in leaves))


# What a predict folder's outputs depend on, each with the words that name it to a user. A run
# into a folder whose record differs in any of them is refused, naming what changed.
INPUTS = {
    "sequence": "the sequence (its folder)",
    "format": "the layout (--format)",
    "frames": "the sequence's frames (files added, removed or renamed)",
    "poses": "the poses (their files, or --pose-convention)",
    "intrinsics": "the intrinsics (their file, --intrinsics or --fx --fy --cx --cy)",
    "depth": "the depth calibration (--depth-scale, --depth-intrinsics)",
    "checkpoint": "the checkpoint (--checkpoint: its weights or settings)",
}


def run_inputs(seq, predictor, settings: PredictSettings) -> dict:
    """{input: digest} of everything a predict folder's outputs depend on: the sequence's
    identity, frame list, poses, calibration, the checkpoints and every setting."""
    depth_k = getattr(seq, "depth_intrinsics", None)
    inputs = {
        "sequence": str(Path(seq.root).resolve()) if Path(str(seq.root)).exists() else str(seq.root),
        "format": seq.format, "frames": _digest(list(seq.names)),
        "poses": _digest(np.asarray(seq.cam_to_world, np.float64)),
        "intrinsics": _digest(np.asarray(seq.intrinsics, np.float64)),
        "depth": _digest(getattr(seq, "depth_scale", None),
                         depth_k if isinstance(depth_k, (str, type(None))) else np.asarray(depth_k)),
        "checkpoint": getattr(predictor, "identity", None),
    }
    for name, value in asdict(settings).items():
        if name != "extra":
            inputs[f"setting {name}"] = _digest(value)
    return inputs


def _check_resume(stamp: Path, inputs: dict) -> None:
    """Refuse a folder whose recorded inputs differ, naming each that changed."""
    if not stamp.is_file():
        return
    recorded = outputs.read_json(stamp, "the settings of the run in this folder")
    before = recorded.get("inputs")
    if before is None:  # a folder from an older version records only a key of its settings
        raise ValueError(f"{stamp.parent} holds a run whose inputs are not recorded ({stamp}); use "
                         "another --out, or delete the folder")
    changed = [INPUTS.get(k, k.replace("setting ", "--").replace("_", "-"))
               for k in sorted(set(before) | set(inputs)) if before.get(k) != inputs.get(k)]
    if changed:
        raise ValueError(f"{stamp.parent} holds a run with other settings: {'; '.join(changed)} "
                         f"changed since ({stamp}). Its outputs would mix the two; use another --out, "
                         "or delete the folder")


def plan_views(seq, keyframes, policy: str, offsets, num_views: int, scene_depth=None,
               log=None, ratio: float = BASELINE_RATIO) -> dict[int, list[int]]:
    """{keyframe: views} (`select_frames`); keyframes that have no views (offsets beyond the
    sequence, no qualifying frame) are left out, `log`ged by name with why; a ValueError when
    none has views."""
    planned, skipped = {}, {}
    for k in keyframes:
        try:
            views = select_frames(seq.cam_to_world, k, policy, offsets, num_views, scene_depth=scene_depth,
                                  ratio=ratio)
        except IndexError as err:
            skipped[k] = str(err)
            continue
        if views:
            planned[k] = views
        else:
            skipped[k] = f"keyframe {k}: the {policy} policy found no view"
    if not planned:
        what = f"offsets {tuple(offsets)}" if policy == "fixed" else f"the {policy} policy"
        raise ValueError(f"{seq.root}: no keyframe of a sequence of {len(seq)} frames has views with {what} "
                         f"({next(iter(skipped.values()))}); choose other --offsets or --keyframes")
    if skipped and log is not None:
        log(f"left out {len(skipped)} keyframe(s) without views: " + "; ".join(list(skipped.values())[:5]))
    return planned


def _available_memory() -> int | None:
    """Bytes the default device can still allocate (an accelerator's limit, else the host's
    MemAvailable), or None where unknown."""
    stats = jax.devices()[0].memory_stats()
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check_memory(compiled, what: str) -> None:
    """A ValueError when a compiled program needs more memory than the device has (XLA's own
    count of its arguments, outputs and temporaries), instead of running out part-way."""
    analysis = compiled.memory_analysis()
    available = _available_memory()
    if analysis is None or available is None:
        return
    needed = analysis.temp_size_in_bytes + analysis.argument_size_in_bytes + analysis.output_size_in_bytes
    if needed > available:
        raise ValueError(f"{what} needs {needed / 2**30:.1f} GiB, and {available / 2**30:.1f} GiB is "
                         "available: use a smaller --size")


# Executables by (jitted function, argument shapes): ensemble members that share a model config
# share `make_refiner`'s jitted function, and so one compilation.
_EXECUTABLES: dict = {}


def _compiled(fn, args):
    """(executable, seconds spent compiling it now: 0 when it was already compiled)."""
    leaves, tree = jax.tree.flatten(args)
    key = (fn, tree, tuple((np.shape(x), np.result_type(x)) for x in leaves))
    if key in _EXECUTABLES:
        return _EXECUTABLES[key], 0.0
    t = time.perf_counter()
    compiled = fn.lower(*args).compile()
    sizes = {tuple(np.shape(x)) for x in leaves if np.ndim(x) >= 4}
    check_memory(compiled, f"inference at images of shape {sorted(sizes)}")
    _EXECUTABLES[key] = compiled
    return compiled, time.perf_counter() - t


class Predictor:
    """A trained DRN (and RAFT, when the flow is RAFT's) compiled once for a working size."""

    def __init__(self, member: Member, flow: str):
        self.meta, self.flow, self.raft = member.meta, flow, member.raft
        # What its outputs depend on: the weights (RAFT's too), the meta, the inference settings.
        self.identity = _digest(weights_digest(member.variables), member.meta,
                                None if member.raft is None else weights_digest(member.raft.variables),
                                {k: float(v) for k, v in member.post(calibrated=True).items()}, flow)
        self.relative = member.sigma_relative
        # The gate, the triangulation's error in sigma and the post-hoc scale fitted after them
        # (as `Member.refiner`), inside the jitted program, before any ensemble mixes members.
        self.post = member.post(calibrated=True)
        variables, raft = member.variables, member.raft
        if flow.startswith("raft"):
            if raft is None:
                raise ValueError(f"flow {flow!r} needs RAFT weights: a checkpoint trained with RAFT "
                                 "flow, or --raft-weights (an orbax folder from `jaxmvd convert`)")
            self._keyframe = make_keyframe_predictor(member.model, variables, raft, flip=flow == "raft_flip",
                                                     normal_source=member.normal_source,
                                                     normal_network=member.normal_network, post=self.post)
            self._args = lambda s: (variables, raft.variables, s["images"], s["K"], s["rel_poses"], self.post)
            self._fn = self._keyframe.jitted
        else:
            self._fn = member.refiner(calibrated=True).jitted
            self._args = None
            self._variables = variables
        self.compile_s = None  # seconds spent compiling, once called

    @property
    def flow_outside(self) -> bool:
        """True where the flow is computed outside the network (DIS, GT), so that it can be shared."""
        return self._args is None

    def __call__(self, sample: dict, flows: tuple | None = None, num_views: int | None = None,
                 view_valid=None) -> tuple[dict, dict]:
        """(outputs without batch axis, timings {flow, network}) of one sample; `flows` =
        (flows, valid) computed elsewhere for this sample (only where `flow_outside`).

        Keyframes of one sequence may have different view counts (the baseline policy): with
        the flow outside the network they are padded to `num_views` (`pad_views`), so that one
        program serves them all; each other shape gets its own executable. `view_valid` [V]
        (optional) leaves views out of the triangulation (views without parallax enough)."""
        timings = {}
        if self._args is None:
            if flows is None:
                t = time.perf_counter()
                flows = compute_flows(sample, self.flow)
                timings["flow"] = time.perf_counter() - t
            flows, valid = flows
            if view_valid is not None:
                valid = valid & np.asarray(view_valid, bool)[:, None, None]
            images, flows, valid, rel_poses = pad_views(sample["images"], flows, valid, sample["rel_poses"],
                                                        num_views or len(flows))
            args = (self._variables, images[None], flows[None], valid[None],
                    sample["K"][None], rel_poses[None], None, self.post)
        else:
            if flows is not None:
                raise ValueError(f"flow {self.flow!r} is computed inside the network; got flows")
            args = self._args(sample)
            if view_valid is not None:
                args = (*args, np.asarray(view_valid, bool))
        compiled, seconds = _compiled(self._fn, args)
        self.compile_s = (self.compile_s or 0.0) + seconds
        t = time.perf_counter()
        out = jax.tree.map(np.asarray, compiled(*args))
        timings["network"] = time.perf_counter() - t
        if self._args is None:  # drop the batch axis (it follows the IRM-step axis where there is one)
            out = {k: v[:, 0] if k in STEP_KEYS else v[0] for k, v in out.items()}
        if not self.post["keep_triangulation"]:
            out.pop("kept_triangulation", None)
        return out, timings


class EnsemblePredictor:
    """The deep ensemble of several `Predictor`s: each runs on the sample (one flow computation
    where they share DIS or GT flow, else their own), and `ensemble_outputs` combines them
    (mean depth; the mixture's variance as a metric sigma; the first member's triangulation)."""

    relative = False  # the combined log-scale is metric

    def __init__(self, members: list[Predictor]):
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")
        self.members = members
        self.identity = _digest([m.identity for m in members])

    @property
    def compile_s(self) -> float | None:
        times = [m.compile_s for m in self.members]
        return None if None in times else sum(times)

    def __call__(self, sample: dict, num_views: int | None = None, view_valid=None) -> tuple[dict, dict]:
        outs, timings, flows = [], {}, None
        # Members with the same outside flow (DIS, GT) run on one computation of it.
        shared = all(m.flow_outside for m in self.members) and len({m.flow for m in self.members}) == 1
        if shared:
            t = time.perf_counter()
            flows = compute_flows(sample, self.members[0].flow)
            timings["flow"] = time.perf_counter() - t
        for member in self.members:
            out, t = member(sample, flows, num_views, view_valid)
            outs.append(out)
            for stage, seconds in t.items():
                timings[stage] = timings.get(stage, 0.0) + seconds
        return ensemble_outputs(outs, [m.relative for m in self.members]), timings


class _StopAfterKeyframe:
    """While active (main thread only): the first Ctrl-C asks the keyframe loop to stop after the
    keyframe it is on; a second one stops at once. A KeyboardInterrupt raised by Python's default
    handler can land inside a garbage-collection callback (JAX's), where it is printed as
    "Exception ignored" and lost, and the run went on to exit 0."""

    def __init__(self, log):
        self.log, self.requested, self._previous = log, False, None

    def _handler(self, signum, frame):
        if self.requested:
            signal.signal(signal.SIGINT, self._previous or signal.default_int_handler)
            raise KeyboardInterrupt
        self.requested = True
        self.log("\nCtrl-C: stopping after this keyframe (the finished ones are kept; Ctrl-C again "
                 "stops at once)")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def predict_sequence(seq, out_dir: Path, predictor: Predictor, settings: PredictSettings,
                     progress: bool = True, log=print) -> dict:
    """Predict every keyframe of `seq` into `out_dir` (layout in the module docstring); returns
    the run summary (also written to OUT/summary.json).

    A folder that holds a run of other inputs (sequence, frames, poses, calibration, checkpoint,
    settings: `run_inputs`) is refused naming what changed; one of the same inputs continues
    (finished keyframes are skipped). Ctrl-C stops after the current keyframe: KeyboardInterrupt."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir} is a file, not a folder: give predict a folder (made if absent)")
    outputs.check_out_folder(out_dir, seq)
    keyframes = parse_keyframes(settings.keyframes or "::5", len(seq))
    planned = plan_views(seq, keyframes, settings.policy, settings.offsets, settings.num_views,
                         settings.scene_depth, log, settings.baseline_ratio)
    outputs.check_writable(out_dir)
    with outputs.folder_lock(out_dir, "predict"):
        return _predict_locked(seq, out_dir, predictor, settings, planned, progress, log)


def _predict_locked(seq, out_dir: Path, predictor, settings: PredictSettings, planned: dict, progress: bool,
                    log) -> dict:
    """`predict_sequence` once OUT is checked and locked."""
    _, protected = outputs.sequence_inputs(seq)
    outputs.refuse_inputs([out_dir / sub / f"{seq.names[k]}{suffix}" for k in planned
                           for sub, suffix in (("depth", ".png"), ("depth", ".npy"), ("uncertainty", ".npy"),
                                               ("uncertainty", ".png"), ("panels", ".png"),
                                               ("frames", ".json"))]
                          + [out_dir / name for name in ("settings.json", "summary.json", "points.ply",
                                                         "mesh.ply")], protected)
    stamp = out_dir / "settings.json"
    inputs = run_inputs(seq, predictor, settings)
    _check_resume(stamp, inputs)
    outputs.write_json(stamp, {"inputs": inputs, **asdict(settings)})

    done, todo = [], []
    for k in planned:
        (done if (out_dir / "frames" / f"{seq.names[k]}.json").is_file() else todo).append(k)
    if done:
        log(f"{len(done)} of {len(planned)} keyframes already in {out_dir}: skipped")
    num_views = max(len(views) for views in planned.values())  # the views of all padded to this
    # Views too near their keyframe for the scene's depth are left out of the triangulation.
    depth = settings.scene_depth
    if todo and depth is None:
        depth = scene_depth_or_none(seq, settings.size, "dis")
    with _StopAfterKeyframe(log) as stop:
        for k in tqdm(todo, desc=f"predict {seq.root.name}", disable=not progress):
            _predict_keyframe(seq, k, planned[k], out_dir, predictor, settings, log, num_views, depth)
            if stop.requested:
                raise KeyboardInterrupt
    summary = summarize_run(seq, out_dir, list(planned), settings, predictor.compile_s)
    ply = fuse_point_cloud(seq, out_dir, summary["frames"], settings)
    summary["point_cloud"] = ply
    outputs.write_json(out_dir / "summary.json", summary)
    return summary


def _predict_keyframe(seq, k: int, views: list[int], out_dir: Path, predictor, settings: PredictSettings,
                      log, num_views: int, scene_depth: float | None) -> None:
    """One keyframe's files; its frames/NAME.json last (the mark of a finished keyframe)."""
    name = seq.names[k]
    t = time.perf_counter()
    sample = build_sample(seq, k, views, settings.size)
    timings = {"read": time.perf_counter() - t}
    view_valid = parallax_views(seq.cam_to_world, k, views, scene_depth)
    if not view_valid.all():
        near = [seq.names[v] for v, ok in zip(views, view_valid) if not ok]
        floor = ("the keyframe's own camera position" if scene_depth is None
                 else f"nearer than {MIN_PARALLAX_RATIO:g} of the scene depth {scene_depth:.3g}")
        log(f"keyframe {name}: view(s) {', '.join(near)} left out of the triangulation ({floor}: too "
            "little parallax)")
    out, net_timings = predictor(sample, num_views=num_views,
                                 view_valid=None if view_valid.all() else view_valid)
    timings.update(net_timings)
    t = time.perf_counter()
    depth = out["depth"][-1]  # clipped to the keyframe's depth range by the refiner
    sigma = sigma_metres(out["log_scale"][-1], depth, predictor.relative).astype(np.float32)
    unknown = bool(np.all(out["sigma_unknown"]))
    if unknown:
        log(f"keyframe {name}: nothing triangulated (views {[seq.names[v] for v in views]} give no usable "
            "parallax: a paused camera, copied poses, or views too near?): its sigma is unknown (at least "
            "the depth range) and it is left out of the point cloud")
    outputs.write_depth_png(out_dir / "depth" / f"{name}.png", depth)
    outputs.write_npy(out_dir / "depth" / f"{name}.npy", depth)
    outputs.write_npy(out_dir / "uncertainty" / f"{name}.npy", sigma)
    # Over --max-sigma, else the scene's own range (a 0.4 m tabletop is not one dark colour).
    vmax = settings.max_sigma or colour_ranges(depth)[2]
    outputs.write_colour_map(out_dir / "uncertainty" / f"{name}.png", sigma, vmax)
    gt = sample["gt_depth"] if seq.has_depth else None
    if settings.panels:
        from jaxmvd.evaluation.report import keyframe_panel

        keyframe_panel(out_dir / "panels" / f"{name}.png", sample["images"][0] / 255.0, out["normals"],
                       out["tri_depth"], depth, sigma, gt, title=f"{seq.root.name} keyframe {name}")
    timings["write"] = time.perf_counter() - t
    kept = np.full(sigma.shape, not unknown)
    if settings.max_sigma:
        kept &= sigma <= settings.max_sigma
    record = {
        "name": name, "index": k, "views": [seq.names[v] for v in views],
        "timings_s": timings,
        "triangulated_pct": float(100 * (out["tri_depth"] > 0).mean()),
        "kept_pct": float(100 * kept.mean()),
        "sigma_unknown": unknown,
        "irm_cost": np.asarray(out["irm_cost"]).tolist(),
    }
    if gt is not None and (gt > 0).any():
        scored = (gt > 0) & (out["tri_depth"] > 0)
        # As the evaluation: both rows on the same pixels (GT and a triangulation), plus the
        # refined depth on every GT pixel; a keyframe with nothing triangulated has the last only.
        record["metrics"] = {"refined_dense": depth_metrics(depth, gt)}
        if scored.any():
            record["metrics"].update(triangulated=depth_metrics(out["tri_depth"], gt, scored),
                                     refined=depth_metrics(depth, gt, scored))
    frame_json = out_dir / "frames" / f"{name}.json"
    outputs.write_json(frame_json, record)


def summarize_run(seq, out_dir: Path, keyframes, settings: PredictSettings, compile_s: float) -> dict:
    records = []
    for k in keyframes:
        path = out_dir / "frames" / f"{seq.names[k]}.json"
        if path.is_file():
            records.append(outputs.read_json(path, "a finished keyframe's record"))
    stages = sorted({s for r in records for s in r["timings_s"]})
    timings = {s: {"median_s": statistics.median([r["timings_s"][s] for r in records if s in r["timings_s"]]),
                   "total_s": sum(r["timings_s"].get(s, 0.0) for r in records)} for s in stages}
    summary = {
        "sequence": str(seq.root), "format": seq.format, "frames": [r["name"] for r in records],
        "units": sequence_units(seq),  # of depth, sigma and the points: metres, or a reconstruction's own
        "settings": {**asdict(settings), "size": list(settings.size), "offsets": list(settings.offsets)},
        "timings": {**timings, "compile_s": compile_s},
        "coverage": {key: float(np.mean([r[key] for r in records])) if records else 0.0
                     for key in ("triangulated_pct", "kept_pct")},
    }
    rows = ("triangulated", "refined", "refined_dense")
    with_gt = {row: [r["metrics"][row] for r in records if row in r.get("metrics", {})] for row in rows}
    if any(with_gt.values()):  # each row over the keyframes that have it
        summary["metrics"] = {row: {m: float(np.mean([x[m] for x in with_gt[row]]))
                                    for m in ("abs_rel", "rmse", "delta_1.25")}
                              for row in rows if with_gt[row]}
        summary["metrics_keyframes"] = {row: len(with_gt[row]) for row in rows}
    return summary


def sequence_units(seq) -> str:
    """What the sequence's poses (hence depth and sigma) are measured in: "metres", or
    "unknown (...)" for poses by structure from motion whose scale was never set."""
    return getattr(seq, "units", "metres")


def fuse_point_cloud(seq, out_dir: Path, frames: list[str], settings: PredictSettings) -> dict:
    """OUT/points.ply from every finished keyframe's depth and sigma NPY files."""
    points, colours, sigmas = [], [], []
    index = {name: i for i, name in enumerate(seq.names)}
    for name in frames:
        record = outputs.read_json(out_dir / "frames" / f"{name}.json", "a finished keyframe's record")
        if record.get("sigma_unknown"):  # nothing triangulated: no depth worth a point
            continue
        depth = np.load(out_dir / "depth" / f"{name}.npy")
        sigma = np.load(out_dir / "uncertainty" / f"{name}.npy")
        frame = seq[index[name]]
        image, K, _ = prepare_frame(frame, settings.size)
        keep = np.isfinite(depth) & (depth > 0)
        if settings.max_sigma is not None:
            keep &= sigma <= settings.max_sigma
        points.append(outputs.backproject(depth, K, frame.cam_to_world, keep))
        colours.append(np.clip(np.round(image[keep]), 0, 255).astype(np.uint8))
        sigmas.append(sigma[keep])
    if not points:
        return {"path": None, "points": 0}
    path = outputs.write_point_cloud(out_dir / "points.ply", np.concatenate(points), np.concatenate(colours),
                                     np.concatenate(sigmas), units=sequence_units(seq))
    return {"path": str(path), "points": int(sum(len(p) for p in points)),
            "max_sigma": settings.max_sigma}
