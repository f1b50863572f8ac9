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
import statistics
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
from jaxmvd.inference import outputs
from jaxmvd.inference.load import Member
from jaxmvd.metrics import depth_metrics
from jaxmvd.pipeline import compute_flows
from jaxmvd.pipeline.keyframe import STEP_KEYS, ensemble_outputs, make_keyframe_predictor, sigma_metres


@dataclass
class PredictSettings:
    keyframes: str | None = None  # a `parse_keyframes` spec ("12", "::5", "10,20,30"); None = every 5th
    policy: str = "fixed"
    offsets: tuple[int, ...] = (-2, -1, 1, 2)
    scene_depth: float | None = None  # the `baseline` policy's (`jaxmvd.pipeline.views.scene_depth`)
    num_views: int = 4
    size: tuple[int, int] = (240, 320)
    flow: str = "dis"
    max_sigma: float | None = None
    calibrated: bool = True  # sigma with the checkpoints' post-hoc scale (False: --no-calibration)
    keep_triangulation: tuple = ()  # each checkpoint's triangulation gate (0: off)
    triangulation_sigma: tuple = ()  # each checkpoint's weight of the triangulation's error in sigma
    panels: bool = True
    extra: dict = field(default_factory=dict)  # recorded only (checkpoint, pose convention, ...)


def _settings_key(settings: PredictSettings) -> str:
    d = asdict(settings)
    d.pop("extra")
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:12]


# Executables by (jitted function, argument shapes): ensemble members that share a model config
# share `make_refiner`'s jitted function, and so one compilation.
_EXECUTABLES: dict = {}


def _compiled(fn, args):
    leaves, tree = jax.tree.flatten(args)
    key = (fn, tree, tuple((np.shape(x), np.result_type(x)) for x in leaves))
    if key not in _EXECUTABLES:
        _EXECUTABLES[key] = fn.lower(*args).compile()
    return _EXECUTABLES[key]


class Predictor:
    """A trained DRN (and RAFT, when the flow is RAFT's) compiled once for a working size."""

    def __init__(self, member: Member, flow: str):
        self.meta, self.flow, self.raft = member.meta, flow, member.raft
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
        self._compiled = None
        self.compile_s = None  # seconds, once compiled

    @property
    def flow_outside(self) -> bool:
        """True where the flow is computed outside the network (DIS, GT), so that it can be shared."""
        return self._args is None

    def __call__(self, sample: dict, flows: tuple | None = None) -> tuple[dict, dict]:
        """(outputs without batch axis, timings {flow, network}) of one sample; `flows` =
        (flows, valid) computed elsewhere for this sample (only where `flow_outside`)."""
        timings = {}
        if self._args is None:
            if flows is None:
                t = time.perf_counter()
                flows = compute_flows(sample, self.flow)
                timings["flow"] = time.perf_counter() - t
            flows, valid = flows
            args = (self._variables, sample["images"][None], flows[None], valid[None],
                    sample["K"][None], sample["rel_poses"][None], None, self.post)
        else:
            if flows is not None:
                raise ValueError(f"flow {self.flow!r} is computed inside the network; got flows")
            args = self._args(sample)
        if self._compiled is None:
            t = time.perf_counter()
            self._compiled = _compiled(self._fn, args)
            self.compile_s = time.perf_counter() - t
        t = time.perf_counter()
        out = jax.tree.map(np.asarray, self._compiled(*args))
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

    @property
    def compile_s(self) -> float | None:
        times = [m.compile_s for m in self.members]
        return None if None in times else sum(times)

    def __call__(self, sample: dict) -> tuple[dict, dict]:
        outs, timings, flows = [], {}, None
        # Members with the same outside flow (DIS, GT) run on one computation of it.
        shared = all(m.flow_outside for m in self.members) and len({m.flow for m in self.members}) == 1
        if shared:
            t = time.perf_counter()
            flows = compute_flows(sample, self.members[0].flow)
            timings["flow"] = time.perf_counter() - t
        for member in self.members:
            out, t = member(sample, flows)
            outs.append(out)
            for stage, seconds in t.items():
                timings[stage] = timings.get(stage, 0.0) + seconds
        return ensemble_outputs(outs, [m.relative for m in self.members]), timings


def predict_sequence(seq, out_dir: Path, predictor: Predictor, settings: PredictSettings,
                     progress: bool = True, log=print) -> dict:
    """Predict every keyframe of `seq` into `out_dir` (layout in the module docstring); returns
    the run summary (also written to OUT/summary.json)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    key = _settings_key(settings)
    stamp = out_dir / "settings.json"
    if stamp.is_file() and json.loads(stamp.read_text()).get("key") != key:
        raise ValueError(f"{out_dir} holds a run with other settings ({stamp}); use another --out, "
                         "or delete the folder")
    stamp.write_text(json.dumps({"key": key, **asdict(settings)}, indent=2, default=list) + "\n")

    keyframes = parse_keyframes(settings.keyframes or "::5", len(seq))
    done, todo = [], []
    for k in keyframes:
        (done if (out_dir / "frames" / f"{seq.names[k]}.json").is_file() else todo).append(k)
    if done:
        log(f"{len(done)} of {len(keyframes)} keyframes already in {out_dir}: skipped")
    for k in tqdm(todo, desc=f"predict {seq.root.name}", disable=not progress):
        name = seq.names[k]
        views = select_frames(seq.cam_to_world, k, settings.policy, settings.offsets, settings.num_views,
                              scene_depth=settings.scene_depth)
        if not views:
            log(f"keyframe {name}: the {settings.policy} policy found no view; skipped")
            continue
        t = time.perf_counter()
        sample = build_sample(seq, k, views, settings.size)
        timings = {"read": time.perf_counter() - t}
        out, net_timings = predictor(sample)
        timings.update(net_timings)
        t = time.perf_counter()
        depth = out["depth"][-1]  # clipped to the keyframe's depth range by the refiner
        sigma = sigma_metres(out["log_scale"][-1], depth, predictor.relative).astype(np.float32)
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
        record = {
            "name": name, "index": k, "views": [seq.names[v] for v in views],
            "timings_s": timings,
            "triangulated_pct": float(100 * (out["tri_depth"] > 0).mean()),
            "kept_pct": float(100 * (sigma <= settings.max_sigma).mean()) if settings.max_sigma else 100.0,
            "irm_cost": np.asarray(out["irm_cost"]).tolist(),
        }
        if gt is not None and (gt > 0).any():
            scored = (gt > 0) & (out["tri_depth"] > 0)
            # As the evaluation: both rows on the same pixels (GT and a triangulation), plus the
            # refined depth on every GT pixel.
            record["metrics"] = {"triangulated": depth_metrics(out["tri_depth"], gt, scored),
                                 "refined": depth_metrics(depth, gt, scored),
                                 "refined_dense": depth_metrics(depth, gt)}
        frame_json = out_dir / "frames" / f"{name}.json"
        outputs._atomic(frame_json, lambda tmp, r=record: tmp.write_text(json.dumps(r, indent=2) + "\n"))
    summary = summarize_run(seq, out_dir, keyframes, settings, predictor.compile_s)
    ply = fuse_point_cloud(seq, out_dir, summary["frames"], settings)
    summary["point_cloud"] = ply
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def summarize_run(seq, out_dir: Path, keyframes, settings: PredictSettings, compile_s: float) -> dict:
    records = []
    for k in keyframes:
        path = out_dir / "frames" / f"{seq.names[k]}.json"
        if path.is_file():
            records.append(json.loads(path.read_text()))
    stages = sorted({s for r in records for s in r["timings_s"]})
    timings = {s: {"median_s": statistics.median([r["timings_s"][s] for r in records if s in r["timings_s"]]),
                   "total_s": sum(r["timings_s"].get(s, 0.0) for r in records)} for s in stages}
    summary = {
        "sequence": str(seq.root), "format": seq.format, "frames": [r["name"] for r in records],
        "settings": {**asdict(settings), "size": list(settings.size), "offsets": list(settings.offsets)},
        "timings": {**timings, "compile_s": compile_s},
        "coverage": {key: float(np.mean([r[key] for r in records])) if records else 0.0
                     for key in ("triangulated_pct", "kept_pct")},
    }
    with_gt = [r for r in records if "metrics" in r]
    if with_gt:
        summary["metrics"] = {row: {m: float(np.mean([r["metrics"][row][m] for r in with_gt]))
                                    for m in ("abs_rel", "rmse", "delta_1.25")}
                              for row in ("triangulated", "refined", "refined_dense")}
    return summary


def fuse_point_cloud(seq, out_dir: Path, frames: list[str], settings: PredictSettings) -> dict:
    """OUT/points.ply from every finished keyframe's depth and sigma NPY files."""
    points, colours, sigmas = [], [], []
    index = {name: i for i, name in enumerate(seq.names)}
    for name in frames:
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
                                     np.concatenate(sigmas))
    return {"path": str(path), "points": int(sum(len(p) for p in points)),
            "max_sigma": settings.max_sigma}
