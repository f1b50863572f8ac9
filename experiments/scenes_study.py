"""The `scenes` recipe, two seeds, with every source and with each room left out in turn; scored on
the held-out SUN3D pairs (DPSNet's protocol, the gate on and off, RMSE after every IRM step, the
refined RMSE over the triangulation's per sample) and on the rooms' held-out frames.

    python experiments/scenes_study.py --workdir runs/scenes_study --json docs/results/scenes.json

Runs (each resumable; the same command continues): WORKDIR/{all,no_hololens,no_redkitchen}_s{SEED},
`python experiments/train.py --config scenes --config.seed=SEED [--config.data.sources.X=]`.
The held-out pairs: experiments/splits/sun3d_heldout.txt (never trained on, never used to choose).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {"all": {}, "no_hololens": {"hololens": ""}, "no_redkitchen": {"redkitchen": ""}}
ROOMS = {"embedded": ("150:200:5", (-2, -1, 1, 2)), "7scenes_redkitchen": ("400:500:5", (-6, -3, 3, 6))}


def train(workdir: Path, seed: int, left_out: dict, steps: int | None, prepared: Path) -> None:
    # One prepared cache for every run: seeds of a variant share their sources' shards (keyed by them).
    cmd = [sys.executable, str(ROOT / "experiments" / "train.py"), "--config", "scenes", "--workdir",
           str(workdir), f"--config.seed={seed}", "--config.loop.progress=False",
           f"--config.data.prepared={prepared}"]
    cmd += [f"--config.data.sources.{k}={v}" for k, v in left_out.items()]
    if steps:
        cmd.append(f"--config.optim.steps={steps}")
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


GATES = (("gate_on", None), ("gate_off", 0.0))  # the checkpoint's triangulation gate, and none


def score_run(workdir: Path, sun3d: Path) -> dict:
    """{gate_on|gate_off: {"sun3d": pooled DPSNet rows, "rooms": room rows}} of one run."""
    from jaxmvd.inference.load import load_members

    out = {}
    for name, gate in GATES:
        member = load_members([workdir], keep_triangulation=gate)[0]
        refiner = member.refiner(False)  # one compiled refiner for both sets
        out[name] = {"sun3d": sun3d_rows(member, refiner, sun3d), "rooms": room_rows(member, refiner)}
    return out


def sun3d_rows(member, refiner, root: Path) -> dict:
    from jaxmvd.data.dataset import list_scenes
    from jaxmvd.evaluation.benchmark import evaluate_split

    scenes = list_scenes(root, str(ROOT / "experiments" / "splits" / "sun3d_heldout.txt"))
    return evaluate_split(scenes, size=tuple(member.size), flow=member.flow, baseline=member.meta["baseline"],
                          refiner=refiner, sigma_relative=member.sigma_relative,
                          sigma_scale=member.sigma_scale, progress=False, log=lambda *a: None)["pooled"]


def room_rows(member, refiner) -> dict:
    from jaxmvd.data.catalog import open_named
    from jaxmvd.data.keyframes import parse_keyframes
    from jaxmvd.evaluation.refined import run_keyframes, summarize

    out = {}
    for name, (keyframes, offsets) in ROOMS.items():
        try:
            seq, _ = open_named(name)
        except FileNotFoundError:
            continue
        res = run_keyframes(name, None, size=tuple(member.size), policy="fixed", offsets=offsets,
                            num_views=len(offsets), flow=member.flow, baseline=member.meta["baseline"],
                            refiner=refiner, sigma_relative=member.sigma_relative,
                            keyframes=parse_keyframes(keyframes, len(seq)), opened=(seq, offsets),
                            sigma_scale=member.sigma_scale, progress=False)
        s = summarize(res)
        tri, ref = res.tri_depth, res.depth[:, -1]
        per = []
        for i in range(len(res.keyframes)):
            m = (res.gt_depth[i] > 0) & (tri[i] > 0)
            if m.any():
                per.append(np.sqrt(np.mean((ref[i][m] - res.gt_depth[i][m]) ** 2))
                           / np.sqrt(np.mean((tri[i][m] - res.gt_depth[i][m]) ** 2)))
        out[name] = {row: {k: s[row][k] for k in ("abs_rel", "rmse", "delta_1.25")}
                     for row in ("triangulated", "refined")}
        out[name]["rmse_per_step"] = s["rmse_per_iteration"]
        out[name]["sigma_coverage_90"] = s["uncertainty"]["calibration"]["coverage"]["90"]
        per = np.asarray(per)
        out[name]["refined_over_triangulated_rmse"] = {"median": float(np.median(per)),
                                                       "above_1.1_pct": float(100 * np.mean(per > 1.1))}
    return out


def report(results: dict) -> str:
    """Markdown tables of a study's JSON: every run (seeds apart), gate on and off."""
    lines = ["| run | gate | SUN3D tri abs_rel | refined abs_rel | δ<1.25 | rmse | σ 90 % | AUSE σ | "
             "refined > 1.1x tri (samples) | RMSE per step | embedded RMSE tri → ref | "
             "RedKitchen RMSE tri → ref |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, row in results.items():
        for gate in ("gate_on", "gate_off"):
            s, rooms = row[gate]["sun3d"], row[gate]["rooms"]
            rel = s.get("refined_over_triangulated_rmse", {})
            room = [f"{v['triangulated']['rmse']:.3f} → {v['refined']['rmse']:.3f}" if v else "-"
                    for v in (rooms.get("embedded"), rooms.get("7scenes_redkitchen"))]
            u = s.get("uncertainty", {})
            lines.append(
                f"| {key} | {gate[5:]} | {s['triangulated']['abs_rel']:.3f} | "
                f"{s['refined']['abs_rel']:.3f} | "
                f"{s['refined']['delta_1.25']:.1f} | {s['refined']['rmse']:.3f} | "
                f"{u.get('coverage', {}).get('90', float('nan')):.1f} | {u.get('ause', float('nan')):.3f} | "
                f"{rel.get('above_1.1_pct', float('nan')):.1f} % | "
                f"{', '.join(f'{x:.3f}' for x in s.get('rmse_per_step', []))} | {room[0]} | {room[1]} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, default=Path("runs/scenes_study"))
    parser.add_argument("--seeds", type=int, nargs="*", default=[0, 1])
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS))
    parser.add_argument("--steps", type=int, help="training steps (default: the config's)")
    parser.add_argument("--sun3d", type=Path, default=ROOT.parent / "shared" / "data" / "demon_sun3d")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--baseline", type=Path,
                        help="a run scored alike without training (e.g. runs/default)")
    parser.add_argument("--report", action="store_true", help="print the JSON's tables and stop")
    args = parser.parse_args()
    if args.report:
        print(report(json.loads(args.json.read_text())))
        return
    warnings.filterwarnings("ignore", category=UserWarning)
    results = {}
    if args.json and args.json.is_file():
        results = json.loads(args.json.read_text())
    if args.baseline and "baseline" not in results:
        results["baseline"] = {"run": str(args.baseline), **score_run(args.baseline, args.sun3d)}
        print(f"baseline {args.baseline}: SUN3D held-out refined abs_rel "
              f"{results['baseline']['gate_on']['sun3d']['refined']['abs_rel']:.4f}", flush=True)
    for variant in args.variants:
        for seed in args.seeds:
            key = f"{variant}_s{seed}"
            if key in results:  # scored by an earlier call of this study
                continue
            workdir = args.workdir / key
            train(workdir, seed, VARIANTS[variant], args.steps, args.workdir / "prepared")
            row = score_run(workdir, args.sun3d)
            timings = workdir / "timings.json"
            if timings.is_file():  # the run's own stage times (data, train, calibrate, eval)
                row["timings_s"] = json.loads(timings.read_text())
            results[key] = row
            s = row["gate_on"]["sun3d"]
            print(f"{key}: SUN3D held-out refined abs_rel {s['refined']['abs_rel']:.4f} (triangulated "
                  f"{s['triangulated']['abs_rel']:.4f}, gt_median {s['gt_median']['abs_rel']:.4f}); rooms "
                  + "; ".join(f"{r} RMSE {v['refined']['rmse']:.3f} vs {v['triangulated']['rmse']:.3f}"
                              for r, v in row["gate_on"]["rooms"].items()), flush=True)
            if args.json:
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
