"""Self-supervised adaptation measured (`python experiments/adaptation_study.py`).

Each case adapts a trained run (`jaxmvd.train.adapt.adapt_checkpoint`) on frames of a target
sequence, images and poses only, and scores the adapted run and the unadapted one on a frame
range of the target with ground truth, by the evaluation's own protocol (`evaluate_ranges`: the
catalogue's offsets, each run's calibrated sigma). Leave-one-source-out as the transfer study:
a run trained on one source, adapted on the other source's frames.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from jaxmvd.data.catalog import open_named
from jaxmvd.data.keyframes import parse_ranges, select_keyframes
from jaxmvd.evaluation.refined import evaluate_ranges, json_summary
from jaxmvd.inference.load import load_members
from jaxmvd.train.adapt import AdaptSettings, adapt_checkpoint

METRICS = ("rmse", "abs_rel", "delta_1.05", "delta_1.25")


@dataclass(frozen=True)
class Case:
    name: str
    source: str  # the trained run (a WORKDIR)
    adapt_on: str  # "SEQ:START:STOP[:STRIDE]": the keyframes adapted on (views from that range)
    score_on: str  # "SEQ:START:STOP": the frames scored (GT)
    settings: AdaptSettings = field(default_factory=AdaptSettings)


def planned_views(spec: str) -> tuple[object, dict[int, list[int]]]:
    """(sequence, {keyframe: views}) of a frame range, views by the catalogue's fixed offsets
    inside the range, as the evaluation chooses them."""
    (frames,) = parse_ranges(spec)
    seq, offsets = open_named(frames.sequence)
    pairs = select_keyframes(seq.cam_to_world, frames, "fixed", offsets, 4, str(seq.root))
    return seq, {int(k): [int(v) for v in views] for k, views in pairs}


def score(workdir: Path, spec: str, progress: bool = True) -> dict:
    """The evaluation's summary (`json_summary`) of the run `workdir` on the frame range `spec`."""
    (member,) = load_members([workdir])
    d = member.meta["data"]
    summaries, _ = evaluate_ranges(member.refiner(calibrated=False), parse_ranges(spec),
                                   size=tuple(d["size"]),
                                   policy="fixed", offsets=(), num_views=4, flow=member.flow,
                                   baseline=member.meta["baseline"], raft=member.raft,
                                   sigma_relative=member.sigma_relative, progress=progress,
                                   sigma_scale=member.sigma_scale)
    return json_summary(summaries)


def run_case(case: Case, out: Path, progress: bool = True) -> dict:
    """Adapt (or resume, or reuse when scored) and score one case; OUT/NAME/scores.json."""
    workdir = out / case.name
    scores = workdir / "scores.json"
    if scores.is_file():
        return json.loads(scores.read_text())
    seq, planned = planned_views(case.adapt_on)
    t = time.perf_counter()
    summary = adapt_checkpoint(seq, planned, Path(case.source), workdir,
                               replace(case.settings, progress=progress))
    adapt_s = time.perf_counter() - t
    result = {"case": {**asdict(case), "settings": asdict(case.settings)}, "adapt": summary,
              "adapt_wall_s": adapt_s, "scores": score(workdir, case.score_on, progress)}
    scores.write_text(json.dumps(result, indent=2) + "\n")
    return result


def unadapted(source: str, spec: str, out: Path, name: str, progress: bool = True) -> dict:
    """The source run's scores on `spec` (cached in OUT/unadapted_NAME.json)."""
    path = out / f"unadapted_{name}.json"
    if path.is_file():
        return json.loads(path.read_text())
    result = score(Path(source), spec, progress)
    path.write_text(json.dumps(result, indent=2) + "\n")
    return result


def row(summary: dict) -> dict:
    """{triangulated.M, refined.M, sigma.coverage_90} of one sequence's summary."""
    out = {f"{r}.{m}": summary[r][m] for r in ("triangulated", "refined") for m in METRICS}
    out["sigma.coverage_90"] = summary["uncertainty"]["calibration"]["coverage"]["90"]
    out["sigma.scale"] = summary["uncertainty"]["calibration"]["sigma_scale"]
    return out
