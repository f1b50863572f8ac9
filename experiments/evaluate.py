"""Evaluate triangulated, classical-baseline and refined depth on any posed RGB-D sequence.

    python experiments/evaluate.py --checkpoint runs/default embedded --keyframes 12
    python experiments/evaluate.py ../shared/data/7scenes_redkitchen --flow gt --offsets -10 -5 5 10
    python experiments/evaluate.py --checkpoint runs/default SEQ --json eval.json --out figures/
    python experiments/evaluate.py --checkpoint runs/seed0 --checkpoint runs/seed1 SEQ  # an ensemble
    python experiments/evaluate.py --checkpoint runs/default /data/scannet --split test  # every scene

SEQUENCE is a folder in any supported layout (ScanNet, 7-Scenes, DeepVideoMVS, TUM RGB-D,
COLMAP text; auto-detected, or --format) or a catalogue name (embedded, hololens_dvmvs,
7scenes_redkitchen, scannet_scene0707_00). Without --checkpoint only the triangulation and the
classical baseline are scored. Prints the protocol, the metric rows, the uncertainty table and
AUSE; writes the JSON ({sequence: {triangulated, baseline, refined, uncertainty}}), the
paper-style panels and the sparsification curves.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from jaxmvd.cli import baseline_ratio_arg
from jaxmvd.data import FORMATS
from jaxmvd.data.keyframes import KEYFRAMES_HELP, parse_keyframes


def _intrinsics(text: str | None):
    """None, 'scaled', (fx, fy, cx, cy) from "fx,fy,cx,cy", or a K file's path."""
    if text is None or text == "scaled":
        return text
    if "," in text:
        values = tuple(float(x) for x in text.split(","))
        if len(values) != 4:
            raise SystemExit(f"error: intrinsics {text!r}: give four numbers fx,fy,cx,cy")
        return values
    return Path(text)


def _check_outputs(parser, args) -> None:
    """Where the results go is checked before the work (an evaluation can take hours)."""
    from jaxmvd.inference.outputs import check_writable

    try:
        if args.json is not None:
            if args.json.is_dir():
                raise ValueError(f"--json {args.json} is a folder: give a file name")
            check_writable(args.json.parent, f"--json {args.json}: its folder")
        figures = args.out if args.checkpoint else None  # (figures only with a checkpoint)
        for flag, folder in (("--save-maps", args.save_maps), ("--out", figures)):
            if folder is not None:
                check_writable(folder, flag)
    except ValueError as err:
        parser.exit(2, f"error: {err}\n")


def _dpsnet(args, *, refiner, raft, flow, baseline, relative, sigma_scale) -> None:
    """--protocol dpsnet: DeMoN's pairs scored as DPSNet scores them."""
    from jaxmvd.data.dataset import list_scenes
    from jaxmvd.evaluation.benchmark import evaluate_split, format_table

    scenes = [scene for root in args.sequences for scene in list_scenes(root, args.split or None)]
    print(f"{len(scenes)} pair(s) of split {args.split!r}, {2 * len(scenes)} samples (each view the target "
          f"once); working size {args.size[0]}x{args.size[1]}, flow {flow}")
    out = evaluate_split(scenes, size=tuple(args.size), flow=flow, baseline=baseline, refiner=refiner,
                         raft=raft, sigma_relative=relative, sigma_scale=sigma_scale)
    pooled = out["pooled"]
    print("DPSNet's protocol: GT at its own resolution, 0.5 <= z <= 10 m, the prediction resized bilinearly "
          "(neither clipped nor scaled), metrics per image then the plain mean over samples; triangulated "
          "and baseline on their own pixels")
    print(format_table(pooled))
    if "uncertainty" in pooled:
        u = pooled["uncertainty"]
        print(f"sigma: 90 % interval covers {u['coverage']['90']:.1f} % of the pixels; AUSE {u['ause']:.3f}")
    print(f"{pooled['samples']} samples, {pooled['no_triangulation']} without a triangulated pixel; "
          f"{pooled['seconds_per_sample']:.2f} s per sample (median)")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {args.json}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sequences", nargs="+", help="sequence folders or catalogue names")
    parser.add_argument("--checkpoint", type=Path, action="append",
                        help="a training WORKDIR (its checkpoints/); repeated: the checkpoints' deep "
                        "ensemble (mean depth, the mixture's variance as the uncertainty)")
    parser.add_argument("--format", default="auto", choices=("auto", *FORMATS))
    parser.add_argument("--keyframes", help=KEYFRAMES_HELP + "; default 12")
    parser.add_argument("--views", type=int, default=4, help="views per keyframe (adaptive policy)")
    parser.add_argument("--offsets", type=int, nargs="+", help="fixed-policy offsets (default: per sequence)")
    parser.add_argument("--policy", default=None, choices=("fixed", "adaptive", "baseline"),
                        help="how views are chosen; default: fixed offsets for a catalogue sequence or "
                             "with --offsets, else baseline (from the poses)")
    parser.add_argument("--baseline-ratio", type=baseline_ratio_arg, default="auto", metavar="R",
                        help="--policy baseline: target camera distance over the scene depth, or 'auto' "
                             "(the default: chosen per sequence by jaxmvd.pipeline.views.choose_ratio)")
    parser.add_argument("--flow", default=None, choices=("gt", "dis", "dis_rot", "raft", "raft_flip"),
                        help="flow source (default: the checkpoint's, else dis)")
    parser.add_argument("--raft-weights", type=Path, help="RAFT weights for --flow raft: an orbax folder")
    parser.add_argument("--raft-variant", default="large", choices=("large", "small"))
    parser.add_argument("--intrinsics", help="the images' K for every sequence: a 3x3 K file or "
                        "fx,fy,cx,cy at the full image size (default: the layout's or catalogue's)")
    parser.add_argument("--depth-intrinsics", help="the depth maps' K: a file, fx,fy,cx,cy, or "
                        "'scaled' (depth registered to colour at another size)")
    parser.add_argument("--size", type=int, nargs=2, metavar=("H", "W"),
                        help="working size (default 240 320; a --size larger than the images is refused)")
    parser.add_argument("--strict", action="store_true",
                        help="frames that lack a file or a finite pose are an error (default: left out)")
    parser.add_argument("--split", help="the arguments are dataset roots: score every scene of this split "
                        "(splits/SPLIT.txt or scannetv2_SPLIT.txt; '' = every scene), one entry per scene "
                        "plus 'pooled' (every keyframe of every scene)")
    parser.add_argument("--protocol", default="jaxmvd", choices=("jaxmvd", "dpsnet"),
                        help="dpsnet: the arguments are roots of DeMoN two-view pairs in DPSNet's layout "
                        "(with --split NAME: the list test_NAME.txt); every view the target once, GT at "
                        "its own resolution, 0.5-10 m, DPSNet's eight metrics per image "
                        "(jaxmvd.evaluation.benchmark); default: the paper's protocol")
    parser.add_argument("--no-calibration", action="store_true",
                        help="the raw sigma, without the checkpoint's post-hoc scale")
    parser.add_argument("--keep-triangulation", type=float, metavar="TAU",
                        help="keep the triangulated depth where its own relative error residual / "
                        "(sqrt_hessian * depth) is at most TAU (default: the checkpoint's; 0: off)")
    parser.add_argument("--mesh", action="store_true",
                        help="also fuse every row's depth into a mesh and score it against the GT depth's "
                             "mesh (accuracy, completeness, Chamfer, precision, recall, F-score at 5 cm)")
    parser.add_argument("--mesh-thresholds", type=float, nargs="+", metavar="T",
                        help="--mesh: also score the sigma-weighted volume meshed where its weight is at "
                             "least T median-sigma pixels, for each T (default only 1)")
    parser.add_argument("--voxel", type=float, help="--mesh voxel size (default 1 %% of the median GT depth)")
    parser.add_argument("--max-sigma", type=float,
                        help="--mesh: the refined_cut row's cut in metres (default sigma <= 0.1 x depth)")
    parser.add_argument("--json", type=Path, help="write the summary here")
    parser.add_argument("--save-maps", type=Path, metavar="DIR",
                        help="also write each sequence's keyframe maps (image, GT, triangulated, refined, "
                             "sigma, K, poses) to DIR/NAME.npz, e.g. for experiments/fusion_weights.py")
    parser.add_argument("--out", type=Path, default=Path("outputs/evaluate"), help="figures folder")
    args = parser.parse_args()
    explicit_size, args.size = args.size is not None, tuple(args.size or (240, 320))
    _check_outputs(parser, args)

    from jaxmvd.data.catalog import catalogued, open_named
    from jaxmvd.data.sample import check_working_size
    from jaxmvd.evaluation.meshes import format_mesh_table, keyframe_cameras, mesh_table
    from jaxmvd.evaluation.refined import (
        format_tables,
        json_summary,
        pool_results,
        run_keyframes,
        save_maps,
        summarize,
    )
    from jaxmvd.evaluation.report import refinement_panel, sparsification_plot
    from jaxmvd.geometry.frames import BASELINE_RATIO
    from jaxmvd.inference.load import EnsembleMismatch, load_members
    from jaxmvd.models import RAFT
    from jaxmvd.models.raft import load_orbax_variables
    from jaxmvd.pipeline import RaftFlow, make_ensemble_refiner
    from jaxmvd.pipeline.views import choose_ratio, scene_depth

    refiner, relative, raft, sigma_scale = None, False, None, 1.0
    baseline = {"window": 7, "weighting": "inverse_residual"}
    if args.raft_weights is not None:  # replaces the checkpoints' own RAFT (which is then not loaded)
        raft = RaftFlow(RAFT(args.raft_variant), load_orbax_variables(args.raft_weights, args.raft_variant))
    flow = args.flow or "dis"
    if args.checkpoint:
        try:
            members = load_members(args.checkpoint, raft=raft, flow=args.flow, size=tuple(args.size),
                                   calibrated=not args.no_calibration,
                                   keep_triangulation=args.keep_triangulation)
        except EnsembleMismatch as err:
            parser.error(str(err))
        if len(members) > 1 and raft is None and any(m.raft is not None for m in members[1:]):
            parser.error("an ensemble's members share the first member's flow: members with their own "
                         "RAFT need --raft-weights (one RAFT for all)")
        first = members[0]
        baseline, raft, flow = first.meta["baseline"], raft or first.raft, args.flow or first.flow
        if len(members) == 1:
            # The scale applied to sigma here, so that the summary also reports the raw sigma.
            refiner, relative = first.refiner(calibrated=False), first.sigma_relative
            sigma_scale = first.sigma_scale
            print(f"sigma scale {sigma_scale:.3f}" + (" (--no-calibration)" if args.no_calibration else
                                                       "" if "sigma_calibration" in first.meta
                                                       else " (the checkpoint has no calibration)"))
        else:  # the ensemble's log-scale is metric; each member's sigma is scaled before mixing
            refiner = make_ensemble_refiner([(m.refiner(), m.sigma_relative) for m in members])
            print(f"deep ensemble of {len(members)} checkpoints; baseline and flow of {args.checkpoint[0]}")
    if flow.startswith("raft") and raft is None:
        parser.error("--flow raft needs --raft-weights (an orbax folder, as "
                     "jaxmvd.models.raft.convert_pth_to_orbax writes it)")

    if args.protocol == "dpsnet":
        _dpsnet(args, refiner=refiner, raft=raft, flow=flow, baseline=baseline, relative=relative,
                sigma_scale=sigma_scale)
        return
    calibration = {"intrinsics": _intrinsics(args.intrinsics),
                   "depth_intrinsics": _intrinsics(args.depth_intrinsics), "strict": args.strict}
    names = list(args.sequences)
    if args.split is not None:  # the arguments are dataset roots: every scene of the split
        from jaxmvd.data.dataset import list_scenes

        names = [str(scene) for root in args.sequences for scene in list_scenes(root, args.split or None)]
        print(f"{len(names)} scene(s) of split {args.split!r}")
    summaries, results, failed = {}, [], []
    for name in names:
        try:
            seq, default_offsets = open_named(name, args.format, **calibration)
        except (OSError, ValueError) as err:
            if args.split is None or args.strict:  # the user's own sequence: a message, no traceback
                hint = (" (a frame range goes in --keyframes START:STOP)"
                        if ":" in name and not Path(name).exists() else "")
                parser.exit(2, f"error: {err}{hint}\n")
            failed.append(f"{name}: {err}")  # a dataset scene that does not open: reported, skipped
            print(f"skipped {name}: {err}")
            continue
        offsets = tuple(args.offsets) if args.offsets else default_offsets
        # Views: --policy as given; else a catalogue sequence's (or --offsets') fixed offsets; else
        # chosen from the poses (`baseline`), relative to the scene depth from the images.
        policy = args.policy or ("fixed" if args.offsets or catalogued(name) else "baseline")
        margin = max(abs(o) for o in offsets) if policy == "fixed" else 0
        try:
            if not seq.has_depth:
                raise ValueError(f"{seq.root} has no depth maps: evaluation scores against ground-truth "
                                 "depth (`jaxmvd predict` runs without it)")
            if explicit_size:  # (the default 240x320 upsamples smaller images, as it always has)
                check_working_size(args.size, seq[0].image.shape[:2], "--size")
            keyframes = parse_keyframes(args.keyframes or "12", len(seq), margin)
            depth = scene_depth(seq, tuple(args.size)) if policy == "baseline" else None
            ratio = BASELINE_RATIO if args.baseline_ratio == "auto" else args.baseline_ratio
            if depth is not None and args.baseline_ratio == "auto":
                ratio, _ = choose_ratio(seq, depth, tuple(args.size), num_views=args.views)
            if depth is not None:
                print(f"{name}: views chosen from the poses, scene depth {depth:.3g}, ratio {ratio:g}")
            res = run_keyframes(name, None, size=tuple(args.size), policy=policy, offsets=offsets,
                                num_views=args.views, flow=flow, baseline=baseline, refiner=refiner,
                                raft=raft,
                                sigma_relative=relative, keyframes=keyframes, format=args.format,
                                calibration=calibration, opened=(seq, default_offsets),
                                sigma_scale=sigma_scale, scene_depth=depth,
                                baseline_ratio=ratio)
            summary = summarize(res)
            if args.save_maps:
                args.save_maps.mkdir(parents=True, exist_ok=True)
                cameras = keyframe_cameras(seq, res.keyframes, args.size)
                stem = re.sub(r"[^A-Za-z0-9._-]+", "_", res.name)  # a name may be a relative path
                save_maps(res, args.save_maps / f"{stem}.npz", *cameras)
            if args.mesh:
                summary.update(mesh_table(res, seq, tuple(args.size), args.voxel, args.max_sigma,
                                          thresholds=args.mesh_thresholds or ()))
        except (IndexError, ValueError) as err:
            if args.split is None or args.strict:
                parser.exit(2, f"error: {name}: {err}\n")
            failed.append(f"{name}: {err}")
            print(f"skipped {name}: {err}")
            continue
        summaries[res.name] = summary
        results.append(res)
    if not results:
        parser.error("no sequence could be evaluated")
    if args.split is not None and len(results) > 1:
        summaries["pooled"] = summarize(pool_results(results))  # every keyframe of every scene
    if failed:
        print(f"{len(failed)} scene(s) skipped: " + "; ".join(failed))
    views = (f"{args.views} views" if args.policy in ("adaptive", "baseline")
             else f"offsets {args.offsets or 'per sequence'}")
    print(f"flow {flow}, policy {args.policy or 'per sequence (catalogue: fixed; else baseline)'}, {views}")
    print(format_tables(summaries, tuple(args.size), baseline))
    if args.mesh:
        print(format_mesh_table(summaries))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(json_summary(summaries), indent=2) + "\n")
        print(f"wrote {args.json}")
    if refiner is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for res in results:
            refinement_panel(res, args.out / f"panel_{res.name}.png")
        sparsification_plot(summaries, args.out / "sparsification.png")
        print(f"figures in {args.out}")


if __name__ == "__main__":
    main()
