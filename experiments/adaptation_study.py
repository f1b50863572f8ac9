"""Self-supervised adaptation, leave one source out (docs/results/adaptation.md).

    python experiments/adaptation_study.py --out runs/adaptation --cases hr_same rh_same

Cases (`--cases`, default all): the HoloLens-trained run adapted on RedKitchen frames 400-499
and scored there (`hr_same`: the transductive use, depth never read) or adapted on RedKitchen
0-379 (`hr_other`); the RedKitchen-trained run adapted on HoloLens 150-199 (`rh_same`) or
0-139 (`rh_other`); the main job's run adapted on RedKitchen 400-499 in a world scaled by 0.2, a
close-range scene (`main_r02`). `--seeds` repeats each case (the runs trained with that seed, the adaptation
too); `--steps`, `--losses` (e.g. `photometric` alone) and `--lr` make the ablation. The source runs are
the transfer study's (`--runs`, default runs/transfer_scalefree). Prints a table; JSON in
OUT/adaptation.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from jaxmvd.studies.adaptation import METRICS, Case, markdown, row, run_case, unadapted
from jaxmvd.train.adapt import AdaptSettings

SOURCES = {"h": "transfer_hololens_seed{seed}", "r": "transfer_7scenes_seed{seed}"}
CASES = {  # name: (source, adapted on, scored on)
    "hr_same": ("h", "7scenes_redkitchen:400:500", "7scenes_redkitchen:400:500"),
    "hr_other": ("h", "7scenes_redkitchen:0:380:4", "7scenes_redkitchen:400:500"),
    "rh_same": ("r", "hololens_dvmvs:150:200", "hololens_dvmvs:150:200"),
    "rh_other": ("r", "hololens_dvmvs:0:140:2", "hololens_dvmvs:150:200"),
    # the main job's run (--main) on RedKitchen in a world scaled by 0.2: a close-range scene
    "main_r02": ("main", "7scenes_redkitchen:400:500", "7scenes_redkitchen:400:500"),
}
SCALES = {"main_r02": 0.2}
LOSSES = ("self_label", "photometric", "smoothness")
# A loss that is on gets its weight in the combination the study measures (self-labels 1,
# photometric 1, smoothness 1e-3, Monodepth2's); not the defaults, which leave two of them off.
ON = {"self_label": 1.0, "photometric": 1.0, "smoothness": 1e-3}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/adaptation"))
    p.add_argument("--runs", type=Path, default=Path("runs/transfer_scalefree"))
    p.add_argument("--main", type=Path, default=Path("runs/default"), help="the main job's run (main_r02)")
    p.add_argument("--cases", nargs="+", choices=sorted(CASES), default=sorted(CASES))
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--steps", type=int, nargs="+", default=[300])
    p.add_argument("--losses", nargs="+", choices=LOSSES, default=list(LOSSES),
                   help="the losses on (the others' weights 0)")
    p.add_argument("--lr", type=float, default=AdaptSettings.learning_rate, help="Adam's learning rate")
    p.add_argument("--calibrate-every", type=int, default=0,
                   help="refit sigma's scale on every N-th keyframe's self-labels (0: the source's)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    weights = {k: (ON[k] if k in args.losses else 0.0) for k in LOSSES}
    tag = ("all" if len(set(args.losses)) == len(LOSSES) else "+".join(args.losses)) + (
        "" if args.lr == AdaptSettings.learning_rate else f"_lr{args.lr:g}") + (
        f"_cal{args.calibrate_every}" if args.calibrate_every else "")
    path = args.out / "adaptation.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    for name in args.cases:
        key, adapt_on, score_on = CASES[name]
        for seed in args.seeds:
            scale = SCALES.get(name, 1.0)
            source = str(args.main if key == "main" else args.runs / SOURCES[key].format(seed=seed))
            suffix = "" if scale == 1.0 else f"_x{scale:g}"
            base = unadapted(source, score_on, args.out, f"{key}{seed}_{score_on.replace(':', '_')}{suffix}",
                             scale, not args.no_progress)
            for steps in args.steps:
                case = Case(f"{name}_s{seed}_{steps}_{tag}", source, adapt_on, score_on,
                            AdaptSettings(steps=steps, seed=seed, learning_rate=args.lr,
                                          calibrate_every=args.calibrate_every, **weights), scale)
                r = run_case(case, args.out, not args.no_progress)
                (scored,) = r["scores"].values()
                (before,) = base.values()
                results[case.name] = {"case": name, "seed": seed, "steps": steps, "losses": tag,
                                      "lr": args.lr,
                                      "unadapted": row(before), "adapted": row(scored),
                                      "adapt": {k: r["adapt"][k] for k in ("keyframes", "held_out",
                                                                          "self_labelled_pct", "calibration",
                                                                          "timings")}}
                # Merged into the file as it is now: another study writing it meanwhile keeps its rows.
                results = {**(json.loads(path.read_text()) if path.is_file() else {}), **results}
                path.write_text(json.dumps(results, indent=2) + "\n")
                (args.out / "adaptation.md").write_text(markdown(results) + "\n")
                a, u = results[case.name]["adapted"], results[case.name]["unadapted"]
                cells = " ".join(f"{m} {a[f'triangulated.{m}']:.3f}/{u[f'refined.{m}']:.3f}/"
                                 f"{a[f'refined.{m}']:.3f}" for m in METRICS)
                print(f"{case.name}: tri/unadapted/adapted {cells}; sigma90 {u['sigma.coverage_90']:.1f} -> "
                      f"{a['sigma.coverage_90']:.1f}", flush=True)


if __name__ == "__main__":
    main()
