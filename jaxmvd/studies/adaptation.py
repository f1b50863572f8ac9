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

import numpy as np

from jaxmvd.data.catalog import open_named
from jaxmvd.data.keyframes import parse_ranges, select_keyframes
from jaxmvd.evaluation.refined import json_summary, run_keyframes, summarize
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
    scale: float = 1.0  # the target's world scaled by this (`Sequence.rescaled`): a closer scene


def _opened(spec: str, scale: float = 1.0):
    (frames,) = parse_ranges(spec)
    seq, offsets = open_named(frames.sequence)
    return frames, (seq if scale == 1.0 else seq.rescaled(scale)), offsets


def planned_views(spec: str, scale: float = 1.0) -> tuple[object, dict[int, list[int]]]:
    """(sequence, {keyframe: views}) of a frame range, views by the catalogue's fixed offsets
    inside the range, as the evaluation chooses them; the world scaled by `scale`."""
    frames, seq, offsets = _opened(spec, scale)
    pairs = select_keyframes(seq.cam_to_world, frames, "fixed", offsets, 4, str(seq.root))
    return seq, {int(k): [int(v) for v in views] for k, views in pairs}


def _results(workdir: Path, spec: str, scale: float, progress: bool):
    """(frame range, KeyframeResults) of the run `workdir` on `spec`: the catalogue's offsets, the
    run's calibrated sigma, the world scaled by `scale`."""
    (member,) = load_members([workdir])
    d = member.meta["data"]
    frames, seq, offsets = _opened(spec, scale)
    res = run_keyframes(frames.sequence, frames, size=tuple(d["size"]), policy="fixed", offsets=offsets,
                        num_views=len(offsets), flow=member.flow, baseline=member.meta["baseline"],
                        refiner=member.refiner(calibrated=False), raft=member.raft,
                        sigma_relative=member.sigma_relative, sigma_scale=member.sigma_scale,
                        opened=(seq, offsets), progress=progress)
    return frames, res


def error_split(workdirs: dict[str, Path], spec: str, scale: float = 1.0, progress: bool = True) -> dict:
    """Where the refined depth's error is: RMSE and abs_rel of the triangulated and of each run's
    refined depth on the scored pixels the gate kept (refined = triangulated there) and on the
    others, and their share of the squared error. Needs runs with the gate on."""
    out = {}
    for name, workdir in workdirs.items():
        _, res = _results(Path(workdir), spec, scale, progress)
        gt, tri, refined = res.gt_depth, res.tri_depth, res.depth[:, -1]
        scored = (gt > 0) & (tri > 0)
        kept = res.extra["kept_triangulation"] & scored
        rows = {}
        for part, mask in (("kept", kept), ("rest", scored & ~kept)):
            for row, pred in (("triangulated", tri), ("refined", refined)):
                e = (pred - gt)[mask]
                rows[f"{part}.{row}.rmse"] = float(np.sqrt(np.mean(e ** 2)))
                rows[f"{part}.{row}.abs_rel"] = float(np.mean(np.abs(e) / gt[mask]))
                rows[f"{part}.{row}.sq_share"] = float(np.sum(e ** 2) / np.sum(((pred - gt)[scored]) ** 2))
            rows[f"{part}.pixels_pct"] = float(100 * mask.sum() / scored.sum())
        out[name] = rows
    return out


def score(workdir: Path, spec: str, scale: float = 1.0, progress: bool = True) -> dict:
    """The evaluation's summary (`json_summary`) of the run `workdir` on the frame range `spec`
    (the world scaled by `scale`): the catalogue's offsets, the run's calibrated sigma."""
    frames, res = _results(Path(workdir), spec, scale, progress)
    name = f"{res.name}[{frames.start}:{frames.stop}]" + ("" if scale == 1.0 else f" x{scale:g}")
    return json_summary({name: summarize(res)})


def run_case(case: Case, out: Path, progress: bool = True) -> dict:
    """Adapt (or resume, or reuse when scored) and score one case; OUT/NAME/scores.json."""
    workdir = out / case.name
    scores = workdir / "scores.json"
    if scores.is_file():
        return json.loads(scores.read_text())
    seq, planned = planned_views(case.adapt_on, case.scale)
    t = time.perf_counter()
    summary = adapt_checkpoint(seq, planned, Path(case.source), workdir,
                               replace(case.settings, progress=progress))
    adapt_s = time.perf_counter() - t
    result = {"case": {**asdict(case), "settings": asdict(case.settings)}, "adapt": summary,
              "adapt_wall_s": adapt_s, "scores": score(workdir, case.score_on, case.scale, progress)}
    scores.write_text(json.dumps(result, indent=2) + "\n")
    return result


def unadapted(source: str, spec: str, out: Path, name: str, scale: float = 1.0,
              progress: bool = True) -> dict:
    """The source run's scores on `spec` (cached in OUT/unadapted_NAME.json)."""
    path = out / f"unadapted_{name}.json"
    if path.is_file():
        return json.loads(path.read_text())
    result = score(Path(source), spec, scale, progress)
    path.write_text(json.dumps(result, indent=2) + "\n")
    return result


def row(summary: dict) -> dict:
    """{triangulated.M, refined.M, sigma.coverage_90} of one sequence's summary."""
    out = {f"{r}.{m}": summary[r][m] for r in ("triangulated", "refined") for m in METRICS}
    out["sigma.coverage_90"] = summary["uncertainty"]["calibration"]["coverage"]["90"]
    out["sigma.scale"] = summary["uncertainty"]["calibration"]["sigma_scale"]
    return out


def markdown(results: dict) -> str:
    """One row per case (`adaptation.json`'s entries): the triangulation, the unadapted and the
    adapted run, each metric as value (ratio to the triangulation's, or points above it)."""
    lines = ["| case | seed | steps | losses | depth | RMSE | abs_rel | δ<1.05 | δ<1.25 | σ 90 % covers |",
             "|---" * 10 + "|"]
    for r in results.values():
        tri = r["adapted"]
        for label, row in (("triangulated", None), ("unadapted", r["unadapted"]), ("adapted", r["adapted"])):
            cells = []
            for m in METRICS:
                t = tri[f"triangulated.{m}"]
                if row is None:
                    cells.append(f"{t:.1f}" if m.startswith("delta") else f"{t:.3f}")
                    continue
                v = row[f"refined.{m}"]
                delta = m.startswith("delta")
                cells.append(f"{v:.1f} ({v - t:+.1f})" if delta else f"{v:.3f} ({v / t:.3f}x)")
            cover = "" if row is None else f"{row['sigma.coverage_90']:.1f}"
            lines.append(f"| {r['case']} | {r['seed']} | {r['steps']} | {r['losses']} | {label} | "
                         + " | ".join(cells) + f" | {cover} |")
    return "\n".join(lines)


def figure(results: dict, path, tag: str = "photometric") -> None:
    """Bars per case and seed of the `tag` runs: RMSE over the triangulation's and δ<1.25 points
    above it, unadapted against adapted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [(k, r) for k, r in results.items() if k.endswith(f"_300_{tag}")]
    labels = [f"{r['case']}\nseed {r['seed']}" for _, r in runs]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    x = np.arange(len(runs))
    for ax, (metric, title) in zip(axes, (("rmse", "RMSE / the triangulation's"),
                                          ("delta_1.25", "δ<1.25 minus the triangulation's (points)"))):
        for i, (label, which) in enumerate((("unadapted", "unadapted"), ("adapted", "adapted"))):
            t = [r["adapted"][f"triangulated.{metric}"] for _, r in runs]
            v = [r[which][f"refined.{metric}"] for _, r in runs]
            y = np.divide(v, t) if metric == "rmse" else np.subtract(v, t)
            ax.bar(x + (i - 0.5) * 0.38, y, 0.38, label=label)
        ax.axhline(1.0 if metric == "rmse" else 0.0, color="k", lw=0.8)
        ax.set_xticks(x, labels, fontsize=8)
        ax.set_title(title, fontsize=10)
    axes[0].legend(fontsize=8)
    fig.suptitle("jaxmvd adapt (photometric loss, 300 steps): the source run before and after", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
