"""Metric scale is only a unit: checkpoints scored on sequences whose depth and camera
translations are multiplied by s (`python experiments/scale_study.py`).

Each target frame range is opened once, rescaled by every s (`Sequence.rescaled`: images and K
unchanged, so the DIS flows are computed once and reused), and every checkpoint is evaluated on
it as `evaluate.py` does (its own triangulation gate, sigma term and post-hoc scale; pixels with
GT and a triangulated depth). A checkpoint's "triangulated" row is its own pipeline's: the
metric (0.1, 10) m gate of the reference, or the scale-free gate of a `depth_scale="median"` DRN.
Rows carry RMSE / s (metres at s = 1) so that every metric should be flat in s for a
scale-equivariant pipeline.
"""

from __future__ import annotations

import numpy as np

from jaxmvd.data.catalog import open_named
from jaxmvd.evaluation.refined import run_keyframes, summarize
from jaxmvd.inference.load import load_members

SCALES = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
METRICS = ("abs_rel", "rmse_over_s", "delta_1.05", "delta_1.25")
# The targets for a scale-free default at every s (ratios to, and points above, its own
# triangulation), and the flatness of abs_rel over s (spread / mean).
TARGETS = {"rmse_ratio": 0.85, "abs_rel_ratio": 0.9, "delta_1.25_gain": 0.0, "delta_1.05_gain": -2.0}
FLATNESS = 0.01


def _row(summary_row: dict, s: float) -> dict:
    return {"abs_rel": summary_row["abs_rel"], "rmse_over_s": summary_row["rmse"] / s,
            "delta_1.05": summary_row["delta_1.05"], "delta_1.25": summary_row["delta_1.25"],
            "coverage": summary_row["coverage"]}


def score_checkpoint(member, frames, seq, offsets, s: float, flow_cache: dict, progress: bool) -> dict:
    """{"triangulated", "refined"} rows (and sigma's 90 % coverage) of one checkpoint on one
    target range of the sequence `seq` (already rescaled by s)."""
    d = member.meta["data"]
    # Views as evaluate.py chooses them by default: the catalogue's fixed offsets.
    res = run_keyframes(frames.sequence, frames, size=tuple(d["size"]), policy="fixed",
                        offsets=offsets, num_views=len(offsets), flow=d["flow"],
                        baseline=member.meta["baseline"], refiner=member.refiner(calibrated=False),
                        sigma_relative=member.sigma_relative, sigma_scale=member.sigma_scale,
                        opened=(seq, offsets), progress=progress, flow_cache=flow_cache)
    summary = summarize(res)
    refined = _row(summary["refined"], s)
    refined["sigma_90"] = summary["uncertainty"]["calibration"]["coverage"]["90"]
    return {"triangulated": _row(summary["triangulated"], s), "refined": refined}


def scale_sweep(groups: dict[str, list], targets, scales=SCALES, progress: bool = True, log=print) -> dict:
    """{target: {label: {s: {"triangulated", "refined"} averaged over the label's checkpoints,
    with "seeds" the per-checkpoint rows}}} for `groups` {label: [WORKDIR, ...]} (each label's
    checkpoints are seeds of one recipe) on `targets` (FrameRanges)."""
    members = {label: [m for wd in wds for m in load_members([wd])] for label, wds in groups.items()}
    out = {}
    for frames in targets:
        seq, offsets = open_named(frames.sequence)
        name = f"{frames.sequence}[{frames.start}:{frames.stop}]"
        cache: dict = {}
        out[name] = {label: {} for label in groups}
        for s in scales:
            scaled = seq.rescaled(s)
            for label, group in members.items():
                rows = [score_checkpoint(m, frames, scaled, offsets, s, cache, progress) for m in group]
                out[name][label][str(s)] = {"seeds": rows, **mean_rows(rows)}
                r = out[name][label][str(s)]
                log(f"{name} s={s:g} {label}: triangulated abs_rel {r['triangulated']['abs_rel']:.3f} "
                    f"rmse/s {r['triangulated']['rmse_over_s']:.3f}; refined abs_rel "
                    f"{r['refined']['abs_rel']:.3f} rmse/s {r['refined']['rmse_over_s']:.3f} "
                    f"d<1.05 {r['refined']['delta_1.05']:.1f} d<1.25 {r['refined']['delta_1.25']:.1f}")
    return out


def merge_sweeps(sweeps: list[dict], groups: dict[str, list[str]]) -> dict:
    """One sweep of several (run apart): label -> the per-checkpoint rows of the listed labels of
    the merged sweeps, averaged again (`mean_rows`), at the scales they all hold."""
    out = {}
    for name in sweeps[0]:
        out[name] = {}
        for label, parts in groups.items():
            found = [sw[name][p] for sw in sweeps for p in parts if p in sw.get(name, {})]
            if len(found) != len(parts):
                raise KeyError(f"{name}: labels {parts} not all in the merged studies")
            scales = [s for s in found[0] if all(s in f for f in found)]
            out[name][label] = {}
            for s in scales:
                rows = [row for f in found for row in f[s]["seeds"]]
                out[name][label][s] = {"seeds": rows, **mean_rows(rows)}
    return out


def mean_rows(rows: list[dict]) -> dict:
    """The mean of several checkpoints' rows, each metric, and its standard deviation."""
    out = {}
    for key in ("triangulated", "refined"):
        metrics = rows[0][key]
        out[key] = {m: float(np.mean([r[key][m] for r in rows])) for m in metrics}
        out[key + "_spread"] = {m: float(np.std([r[key][m] for r in rows])) for m in metrics}
    return out


def check_targets(sweep: dict, label: str) -> dict:
    """For checkpoint group `label`: per target and s, the ratios and gains against its own
    triangulation and whether each meets TARGETS; per target, abs_rel's spread over s relative to
    its mean (flat: at most FLATNESS)."""
    out = {}
    for name, by_label in sweep.items():
        rows = by_label[label]
        per_s = {}
        for s, r in rows.items():
            t, f = r["triangulated"], r["refined"]
            got = {"rmse_ratio": f["rmse_over_s"] / t["rmse_over_s"],
                   "abs_rel_ratio": f["abs_rel"] / t["abs_rel"],
                   "delta_1.25_gain": f["delta_1.25"] - t["delta_1.25"],
                   "delta_1.05_gain": f["delta_1.05"] - t["delta_1.05"]}
            met = {k: (v <= TARGETS[k] if k.endswith("ratio") else v >= TARGETS[k]) for k, v in got.items()}
            per_s[s] = {"values": got, "met": met}
        abs_rel = np.asarray([r["refined"]["abs_rel"] for r in rows.values()])
        flat = float((abs_rel.max() - abs_rel.min()) / abs_rel.mean())
        out[name] = {"per_scale": per_s, "abs_rel_spread": flat, "flat": flat <= FLATNESS,
                     "all_met": all(all(v["met"].values()) for v in per_s.values()) and flat <= FLATNESS}
    return out


def markdown(sweep: dict, checks: dict | None = None) -> str:
    """One table per target: every label's triangulated and refined rows at every s."""
    lines = []
    for name, by_label in sweep.items():
        lines += [f"### {name}", "",
                  "| checkpoint | s | depth | abs_rel | RMSE / s (m) | δ<1.05 | δ<1.25 | σ 90 % covers |",
                  "|---|---|---|---|---|---|---|---|"]
        for label, rows in by_label.items():
            for s, r in rows.items():
                for key in ("triangulated", "refined"):
                    x, sd = r[key], r[key + "_spread"]
                    seeds = len(r["seeds"]) > 1

                    def cell(m, fmt, x=x, sd=sd, seeds=seeds):
                        return fmt.format(x[m]) + (f" ± {fmt.format(sd[m])}" if seeds else "")

                    cover = f"{cell('sigma_90', '{:.1f}')} %" if key == "refined" else "-"
                    lines.append(f"| {label} | {s} | {key} | {cell('abs_rel', '{:.3f}')} | "
                                 f"{cell('rmse_over_s', '{:.3f}')} | {cell('delta_1.05', '{:.1f}')} | "
                                 f"{cell('delta_1.25', '{:.1f}')} | {cover} |")
        if checks and name in checks:
            c = checks[name]
            lines += ["", f"abs_rel spread over s: {100 * c['abs_rel_spread']:.2f} % of its mean "
                          f"({'flat' if c['flat'] else 'not flat'}, target <= {100 * FLATNESS:.0f} %); "
                          f"targets at every s (RMSE <= {TARGETS['rmse_ratio']}x, abs_rel <= "
                          f"{TARGETS['abs_rel_ratio']}x, δ<1.25 >= +0, δ<1.05 >= -2 points against its own "
                          "triangulation): " + ("all met" if c["all_met"] else "not all met"), ""]
            for s, v in c["per_scale"].items():
                vals = v["values"]
                miss = [k for k, ok in v["met"].items() if not ok]
                lines.append(f"- s = {s}: RMSE x{vals['rmse_ratio']:.3f}, "
                             f"abs_rel x{vals['abs_rel_ratio']:.3f}, "
                             f"δ<1.25 {vals['delta_1.25_gain']:+.1f}, δ<1.05 {vals['delta_1.05_gain']:+.1f}"
                             + (f" (missed: {', '.join(miss)})" if miss else ""))
        lines.append("")
    return "\n".join(lines)


def plot(sweep: dict, path, title: str = "") -> None:
    """Metric against s (log axis): one row per target, one column per metric; the refined rows
    of every label (solid) and their triangulations (dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(sweep)
    fig, axes = plt.subplots(len(names), len(METRICS), figsize=(4 * len(METRICS), 3.2 * len(names)),
                             squeeze=False)
    labels = {"abs_rel": "abs_rel", "rmse_over_s": "RMSE / s (m)", "delta_1.05": "δ<1.05 (%)",
              "delta_1.25": "δ<1.25 (%)"}
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, name in enumerate(names):
        for j, metric in enumerate(METRICS):
            ax = axes[i, j]
            for c, (label, rows) in enumerate(sweep[name].items()):
                s = np.asarray([float(k) for k in rows])
                for key, style in (("refined", "-o"), ("triangulated", "--")):
                    y = np.asarray([r[key][metric] for r in rows.values()])
                    ax.plot(s, y, style, color=colours[c % len(colours)], ms=3,
                            label=f"{label}: {key}" if (i, j) == (0, 0) else None)
            ax.set_xscale("log")
            ax.set_xlabel("world scale s")
            ax.set_title(f"{name}: {labels[metric]}", fontsize=9)
            ax.grid(alpha=0.3)
    fig.legend(loc="lower center", ncol=3, fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.08, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)
