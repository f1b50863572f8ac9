"""Leave one source out: train on one real source, score on its own held-out frames and on
sources it never saw (`python experiments/transfer.py`).

Each source is a config (experiments/configs/transfer_*.py) whose `transfer.targets` names the
other sources' frame ranges. A run is trained (or resumed, or reused when finished) by
`run_experiment`, which also fits sigma's post-hoc scale on the config's calibration frames and
scores the held-out frames of its own source; its checkpoint is then scored on every target
with the calibrated sigma. Rows: source -> target, triangulated / baseline / refined, every
metric of `depth_metrics`, sigma's calibration (coverage of the 50/80/90 % Laplace intervals,
NLL, the scale) and ranking (AUSE against the triangulation residual's, share of the oracle's
gain at 90 % kept). Means over seeds, with their standard deviation ("spread").
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from jaxmvd.data.dataset import parse_sources
from jaxmvd.evaluation.refined import evaluate_ranges, json_summary
from jaxmvd.inference.load import load_members
from jaxmvd.train.experiment import run_experiment
from jaxmvd.train.settings import settings_from_dict

ROWS = ("triangulated", "baseline", "refined")
TABLE = ("rmse", "abs_rel", "delta_1.05", "delta_1.10", "delta_1.25")


def transfer_section(config: dict) -> dict:
    """config["transfer"] (popped): {"targets": "SEQ:START:STOP,..."}."""
    section = config.pop("transfer", None)
    if not section or not section.get("targets"):
        raise ValueError(f"config {config.get('name')!r} has no transfer.targets "
                         "(the other sources to score on)")
    return dict(section)


def run_source(workdir: Path, config: dict, seed: int, progress: bool = True) -> dict:
    """Train (or reuse) one source's run and score it: {target name: summary} with the run's own
    held-out frames first ("same source"), then every transfer target."""
    config = copy.deepcopy(config)
    targets = parse_sources(transfer_section(config)["targets"])
    config["seed"] = seed
    config.setdefault("loop", {})["progress"] = progress
    settings = settings_from_dict(config)
    scores = workdir / "transfer_scores.json"
    if scores.is_file():
        return json.loads(scores.read_text())
    own = run_experiment(workdir, settings)
    (member,) = load_members([workdir])
    d = settings.data
    summaries, _ = evaluate_ranges(member.refiner(calibrated=False), targets, size=d.size, policy=d.policy,
                                   offsets=d.offsets, num_views=d.num_views, flow=d.flow,
                                   baseline=member.meta["baseline"], raft=member.raft,
                                   sigma_relative=member.sigma_relative, progress=progress,
                                   sigma_scale=member.sigma_scale)
    out = {"same_source": own, "targets": json_summary(summaries)}
    scores.write_text(json.dumps(out, indent=2) + "\n")
    return out


def _flat(summary: dict) -> dict[str, float]:
    """One sequence's numbers as flat {row.metric: value}."""
    out = {f"{row}.{k}": v for row in ROWS for k, v in summary[row].items() if isinstance(v, (int, float))}
    u = summary["uncertainty"]
    c = u["calibration"]
    out.update({f"sigma.coverage_{p}": v for p, v in c["coverage"].items()})
    out.update({"sigma.nll": c["nll"], "sigma.scale": c["sigma_scale"], "sigma.raw_nll": c["raw"]["nll"],
                **{f"sigma.raw_coverage_{p}": v for p, v in c["raw"]["coverage"].items()},
                "sigma.ause": u["ause"], "sigma.ause_residual": u["ause_residual"],
                "sigma.share_of_oracle_gain_90": summary["gains"]["share_of_oracle_gain_90"]})
    return out


def aggregate(per_seed: dict[int, dict]) -> dict:
    """{"source -> target" pairs: {"mean": flat, "spread": flat, "seeds": [...]}} over seeds."""
    pairs: dict[str, list[dict]] = {}
    for scored in per_seed.values():
        for name, summary in scored["same_source"].items():
            pairs.setdefault(f"{name} (same source)", []).append(_flat(summary))
        for name, summary in scored["targets"].items():
            pairs.setdefault(name, []).append(_flat(summary))
    out = {}
    for pair, flats in pairs.items():
        keys = flats[0].keys()
        out[pair] = {"mean": {k: float(np.mean([f[k] for f in flats])) for k in keys},
                     "spread": {k: float(np.std([f[k] for f in flats])) for k in keys},
                     "seeds": sorted(per_seed)}
    return out


def format_table(results: dict[str, dict]) -> str:
    """Markdown: one row per source -> target and depth row; sigma's calibration per pair."""
    lines = ["| trained on | scored on | depth | " + " | ".join(TABLE) + " |",
             "|---" * (len(TABLE) + 3) + "|"]
    for source, pairs in results.items():
        for pair, r in pairs.items():
            m, sp = r["mean"], r["spread"]
            for row in ROWS:
                cells = []
                for k in TABLE:
                    v, s = m[f"{row}.{k}"], sp[f"{row}.{k}"]
                    fmt = ".1f" if k.startswith("delta") else ".3f"
                    cells.append(f"{v:{fmt}}" + (f" ± {s:{fmt}}" if len(r["seeds"]) > 1 else ""))
                lines.append(f"| {source} | {pair} | {row} | " + " | ".join(cells) + " |")
    lines += ["", "sigma (calibrated by the source's own post-hoc scale): % of pixels inside the central "
              "50 / 80 / 90 % Laplace intervals (calibrated: those numbers), NLL, the raw sigma's 90 % "
              "coverage, AUSE (triangulation residual's), share of the oracle's RMSE gain at 90 % kept:", "",
              "| trained on | scored on | scale | 50 % | 80 % | 90 % | NLL | raw 90 % | AUSE (residual) "
              "| share |",
              "|---" * 10 + "|"]
    for source, pairs in results.items():
        for pair, r in pairs.items():
            m = r["mean"]
            lines.append(f"| {source} | {pair} | {m['sigma.scale']:.2f} | {m['sigma.coverage_50']:.1f} | "
                         f"{m['sigma.coverage_80']:.1f} | {m['sigma.coverage_90']:.1f} | "
                         f"{m['sigma.nll']:.3f} | {m['sigma.raw_coverage_90']:.1f} | "
                         f"{m['sigma.ause']:.3f} ({m['sigma.ause_residual']:.3f}) | "
                         f"{100 * m['sigma.share_of_oracle_gain_90']:.0f} % |")
    return "\n".join(lines)
