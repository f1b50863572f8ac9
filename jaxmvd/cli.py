"""The `jaxmvd` command: predict, fuse, adapt, evaluate, train, poses, convert, check, synth, prepare.

    jaxmvd check SEQUENCE                                  # poses, intrinsics, depth scale
    jaxmvd predict SEQUENCE --checkpoint runs/default --out out/   # depth, uncertainty, PLY
    jaxmvd predict SEQUENCE --checkpoint runs/s0 --checkpoint runs/s1 --out out/  # an ensemble
    jaxmvd fuse SEQUENCE --checkpoint runs/default --out out/      # predict, then a sigma-weighted mesh
    jaxmvd adapt SEQUENCE --checkpoint runs/default --workdir runs/mine  # fine-tune on it, no depth
    jaxmvd predict SEQUENCE --checkpoint runs/default --out out/ --adapt  # adapt, then predict
    jaxmvd evaluate --checkpoint runs/default SEQUENCE     # = python experiments/evaluate.py
    jaxmvd poses VIDEO_OR_FOLDER --out SEQ                 # poses by structure from motion (pycolmap)
    jaxmvd predict PHOTOS --poses sfm --checkpoint runs/default --out out/  # the two in one
    jaxmvd train --config smoke --workdir runs/smoke       # = python experiments/train.py
    jaxmvd convert --raft raft-things.pth --out weights/raft      # PyTorch -> orbax
    jaxmvd synth data/synth --scenes 20 --frames 40 --size 64 96   # a procedural many-scene dataset
    jaxmvd prepare data/synth --split train --out cache/ --config smoke  # its training cache

SEQUENCE is a folder in any supported layout (ScanNet, 7-Scenes, DeepVideoMVS, TUM RGB-D, COLMAP
text; auto-detected, or --format) or a catalogue name (embedded, hololens_dvmvs, ...).
`jaxmvd SUBCOMMAND --help` explains each.
"""

from __future__ import annotations

import argparse
import math
import runpy
import sys
import warnings
from pathlib import Path

from jaxmvd.data.keyframes import KEYFRAMES_HELP, parse_keyframes
from jaxmvd.data.readers import FORMATS
from jaxmvd.data.sequence import POSE_CONVENTIONS
from jaxmvd.geometry.frames import BASELINE_RATIO


def _add_sequence_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("the sequence and its calibration")
    g.add_argument("sequence", help="sequence folder or catalogue name")
    g.add_argument("--format", default="auto", choices=("auto", *FORMATS), help="layout (default: detect)")
    g.add_argument("--pose-convention", default="cam_to_world", choices=POSE_CONVENTIONS,
                   help="what the pose files hold (default cam_to_world, the convention)")
    g.add_argument("--intrinsics", type=Path,
                   help="a text file with a 3x3 K (or ScanNet 4x4, or the four numbers fx fy cx cy) "
                        "for the full-size images; overrides the layout's own")
    for name in ("fx", "fy", "cx", "cy"):
        g.add_argument(f"--{name}", type=float, help="intrinsics, pixels at the full image size (all four)")
    g.add_argument("--depth-scale", type=float,
                   help="depth file values per metre (default: the layout's; 1000 = millimetres)")
    g.add_argument("--depth-intrinsics",
                   help="'scaled' (depth registered to colour at another size) or a K file for depth")
    g.add_argument("--max-dt", type=_positive_seconds, metavar="S",
                   help="TUM RGB-D: the largest time between a colour frame and its depth and pose "
                        "(default 0.02 s); frames without both are left out, with a warning")


def _positive(unit: str):
    """An argparse type: a finite number of `unit` > 0 (0, negative or nan would keep nothing)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not 0.0 < value < float("inf"):
            raise argparse.ArgumentTypeError(f"{text!r}: give a finite number of {unit} > 0")
        return value

    return parse


_positive_metres, _positive_seconds = _positive("metres"), _positive("seconds")


def _check_out(out: Path) -> None:
    """--out must be a folder (or not exist yet): refused before any work."""
    if out.exists() and not out.is_dir():
        raise SystemExit(f"error: --out {out} is a file, not a folder: give a folder (made if absent)")


def _open(args):
    from jaxmvd.data.catalog import open_named

    intrinsics = args.intrinsics
    given = [getattr(args, n) for n in ("fx", "fy", "cx", "cy")]
    if any(v is not None for v in given):
        if not all(v is not None for v in given):
            raise SystemExit("error: --fx --fy --cx --cy go together (all four)")
        if intrinsics is not None:
            raise SystemExit("error: give --intrinsics FILE or --fx --fy --cx --cy, not both")
        intrinsics = tuple(given)
    # A catalogue name brings its own calibration (7-Scenes' colour K); given values replace it.
    return open_named(args.sequence, args.format, intrinsics=intrinsics,
                      pose_convention=args.pose_convention, depth_scale=args.depth_scale,
                      depth_intrinsics=args.depth_intrinsics, strict=args.strict, max_dt=args.max_dt)


def _add_mesh_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("the fused mesh (OUT/mesh.ply)")
    g.add_argument("--mesh", action="store_true",
                   help="fuse the keyframes' depth into a TSDF and write its mesh (as `jaxmvd fuse`)")
    g.add_argument("--voxel", type=_positive_metres,
                   help="voxel size (pose units; default 1 %% of the median depth)")
    g.add_argument("--trunc", type=_positive_metres, help="truncation distance (default 4 voxels)")
    g.add_argument("--rerun", type=Path, metavar="FILE.rrd",
                   help="also write a Rerun recording: cameras, images, depth, sigma, the points and mesh "
                        "(needs rerun-sdk: the viewer extra)")
    g.add_argument("--weights", default="sigma", choices=("sigma", "uniform"),
                   help="per-pixel fusion weights: 1/sigma^2 (capped) or uniform; pixels above "
                        "--max-sigma are left out either way")


def _views(args, seq, default_offsets, size) -> tuple[str, tuple[int, ...], float | None]:
    """(policy, offsets, scene depth) of a command's views: --policy as given; else fixed
    offsets where --offsets or the catalogue gives them; else views chosen from the poses
    (`baseline`, relative to the scene depth estimated from the images and poses, at
    --baseline-ratio)."""
    from jaxmvd.data.catalog import catalogued
    from jaxmvd.pipeline.views import choose_ratio, scene_depth

    policy = args.policy or ("fixed" if args.offsets or catalogued(args.sequence) else "baseline")
    offsets = tuple(args.offsets or default_offsets)
    auto = getattr(args, "baseline_ratio", None) == "auto"
    if auto:  # resolved here once, so that every later use sees a number
        args.baseline_ratio = BASELINE_RATIO
    if policy != "baseline":
        return policy, offsets, None
    depth = scene_depth(seq, size)
    chosen = ""
    if auto:
        args.baseline_ratio, shares = choose_ratio(seq, depth, size, num_views=args.views)
        chosen = (" (--baseline-ratio auto: usable pixels " + ", ".join(f"{r:g}: {v:.0%}" for r, v in
                                                                        shares.items()) + ")")
    print(f"views chosen from the poses (--policy baseline): baseline / scene depth near "
          f"{args.baseline_ratio:g}{chosen}, scene depth {depth:.3g} (pose units) from the images and poses")
    return policy, offsets, depth


def _run_check(seq, offsets, strict: bool, policy: str = "fixed", scene_depth: float | None = None,
               num_views: int = 4, ratio: float = BASELINE_RATIO) -> bool:
    from jaxmvd.geometry import select_frames
    from jaxmvd.geometry.frames import BASELINE_BAND
    from jaxmvd.inference.checks import MIN_BASELINE_RATIO, check_sequence

    def views_of(ref):
        return select_frames(seq.cam_to_world, ref, policy, offsets, num_views, scene_depth=scene_depth,
                             ratio=ratio)

    # Views the baseline policy chose at a small ratio (--baseline-ratio auto found it best) are
    # judged against that ratio's band, not the fixed offsets' threshold.
    min_ratio = min(MIN_BASELINE_RATIO, ratio / BASELINE_BAND) if policy == "baseline" else MIN_BASELINE_RATIO
    report = check_sequence(seq, offsets=offsets, views_of=views_of, min_ratio=min_ratio)
    print(report.format())
    if report.problems and strict:
        raise SystemExit(f"stopped: {len(report.problems)} problem(s) found by the checks (--strict)")
    return report.ok


def cmd_check(args) -> int:
    seq, default_offsets = _open(args)
    dropped = f", {len(seq.dropped_frames)} left out" if seq.dropped_frames else ""
    print(f"{seq}: {len(seq)} frames{dropped}")
    policy, offsets, depth = _views(args, seq, default_offsets, (240, 320))
    ok = _run_check(seq, offsets, strict=False, policy=policy, scene_depth=depth, num_views=args.views,
                    ratio=args.baseline_ratio)
    return 0 if ok else 1


def cmd_predict(args) -> int:
    from jaxmvd.data.sample import check_working_size
    from jaxmvd.inference.load import EnsembleMismatch, load_members
    from jaxmvd.inference.outputs import check_out_folder, check_writable, write_json
    from jaxmvd.inference.predict import (
        EnsemblePredictor,
        Predictor,
        PredictSettings,
        plan_views,
        predict_sequence,
    )
    from jaxmvd.models import RAFT
    from jaxmvd.models.raft import load_orbax_variables
    from jaxmvd.pipeline import RaftFlow

    _check_out(args.out)
    if args.poses == "sfm":
        from jaxmvd.sfm import reconstruct_sequence

        source = Path(args.sequence)
        if not source.exists():
            raise SystemExit(f"error: {source} does not exist (a folder of images or a video file)")
        check_writable(args.out)
        reconstruct_sequence(source, args.out / "poses", _poses_settings(args))
        args.sequence, args.format = str(args.out / "poses"), "colmap"
    if args.rerun is not None:
        import importlib.util

        if importlib.util.find_spec("rerun") is None:
            raise SystemExit("error: --rerun needs rerun-sdk: pip install 'jaxmvd[viewer]' (or rerun-sdk)")
    seq, default_offsets = _open(args)
    print(f"{seq}: {len(seq)} frames")
    # Input that is easy to check fails before any loading: --out, --keyframes, --size, the views.
    check_out_folder(args.out, seq)
    keyframes = parse_keyframes(args.keyframes or "::5", len(seq))
    image_size = seq[keyframes[0]].image.shape[:2]
    if args.size:
        check_working_size(args.size, image_size, "--size")
    policy, offsets, depth = _views(args, seq, default_offsets, tuple(args.size or (240, 320)))
    plan_views(seq, keyframes, policy, offsets, args.views, depth, ratio=args.baseline_ratio)
    check_writable(args.out)
    if not args.no_check:
        if not _run_check(seq, offsets, args.strict, policy, depth, args.views, args.baseline_ratio):
            warnings.warn("the checks found problems (above); predicting anyway (--strict stops)",
                          stacklevel=1)
    if args.adapt is not None:
        args.checkpoint = [_adapt_for_predict(args, seq, policy, offsets, depth, keyframes)]
    raft = None  # --raft-weights replaces the checkpoints' own RAFT, which is then not loaded
    if args.raft_weights is not None:
        raft = RaftFlow(RAFT(args.raft_variant), load_orbax_variables(args.raft_weights, args.raft_variant),
                        args.raft_iters)
    try:
        members = load_members(args.checkpoint, raft=raft, flow=args.flow, size=args.size,
                               calibrated=not args.no_calibration,
                               keep_triangulation=args.keep_triangulation)
    except EnsembleMismatch as err:
        raise SystemExit(f"error: {err}") from None
    flow = args.flow or members[0].flow
    predictors = [Predictor(member, flow) for member in members]
    predictor = predictors[0] if len(predictors) == 1 else EnsemblePredictor(predictors)
    size = tuple(args.size or members[0].size)  # the checkpoint's own size may upsample small images
    if len(predictors) > 1:
        print(f"deep ensemble of {len(predictors)} checkpoints (flow {flow}, size {size[0]}x{size[1]})")
    settings = PredictSettings(
        keyframes=args.keyframes, policy=policy, offsets=offsets, scene_depth=depth,
        baseline_ratio=args.baseline_ratio, num_views=args.views, size=size,
        flow=flow, max_sigma=args.max_sigma, calibrated=not args.no_calibration, panels=not args.no_panels,
        keep_triangulation=tuple(m.triangulation_gate for m in members),
        triangulation_sigma=tuple(m.triangulation_sigma for m in members),
        extra={"checkpoint": str(args.checkpoint[0]) if len(args.checkpoint) == 1
               else [str(c) for c in args.checkpoint], "pose_convention": args.pose_convention,
               "sigma_scale": [m.sigma_scale for m in members]})
    try:
        summary = predict_sequence(seq, args.out, predictor, settings, progress=not args.no_progress)
    except KeyboardInterrupt:
        done = len(list((args.out / "frames").glob("*.json")))
        print(f"interrupted: {done} finished keyframe(s) kept in {args.out}; the same command continues",
              file=sys.stderr)
        return 130
    if args.mesh:
        from jaxmvd.inference.fusion import fuse_predictions

        summary["mesh"] = fuse_predictions(seq, args.out, summary["frames"], size, weights=args.weights,
                                           max_sigma=args.max_sigma, voxel=args.voxel, trunc=args.trunc)
        write_json(args.out / "summary.json", summary)
    if args.rerun is not None:
        from jaxmvd.inference.viewer import write_recording

        print(f"Rerun recording {write_recording(args.rerun, seq, args.out, summary['frames'], size)} "
              f"(open it with `rerun {args.rerun}`)")
    t = summary["timings"]
    stages = ", ".join(f"{s} {v['median_s'] * 1e3:.0f} ms" for s, v in t.items() if s != "compile_s")
    compiled = "" if t["compile_s"] is None else f"; compile {t['compile_s']:.1f} s"
    print(f"{len(summary['frames'])} keyframes in {args.out} (per keyframe: {stages}{compiled}); "
          f"point cloud {summary['point_cloud']['points']} points")
    if "metrics" in summary:
        m = summary["metrics"]
        print("vs GT: " + "; ".join(f"{row} abs_rel {m[row]['abs_rel']:.3f} rmse {m[row]['rmse']:.3f} "
                                    f"d<1.25 {m[row]['delta_1.25']:.1f}" for row in m))
    return 0


def _adapt_settings(args, steps: int):
    from jaxmvd.train.adapt import AdaptSettings

    crop = tuple(args.crop) if args.crop and all(args.crop) else None  # 0 0: whole keyframes
    return AdaptSettings(steps=steps, batch_size=args.batch_size, crop=crop,
                         learning_rate=args.lr, seed=args.seed, self_label=args.self_label,
                         photometric=args.photometric, smoothness=args.smoothness, tau=args.tau,
                         self_label_sigma=args.self_label_sigma,
                         calibrate_every=args.calibrate_every, progress=not args.no_progress,
                         kill_at_step=args.kill_at_step)


def _adapt_for_predict(args, seq, policy, offsets, depth, keyframes) -> Path:
    """predict --adapt: the one checkpoint adapted into OUT/adapted on predict's own keyframes and
    views; returns the adapted run's folder."""
    from jaxmvd.inference.predict import plan_views
    from jaxmvd.train.adapt import adapt_checkpoint

    if len(args.checkpoint) != 1:
        raise SystemExit("error: --adapt adapts one checkpoint; give one --checkpoint")
    planned = plan_views(seq, keyframes, policy, offsets, args.views, depth, ratio=args.baseline_ratio)
    workdir = args.out / "adapted"
    adapt_checkpoint(seq, planned, args.checkpoint[0], workdir, _adapt_settings(args, args.adapt),
                     size=args.size, flow=args.flow)
    return workdir


def cmd_adapt(args) -> int:
    from jaxmvd.data.sample import check_working_size
    from jaxmvd.inference.outputs import check_out_folder, check_writable
    from jaxmvd.inference.predict import plan_views
    from jaxmvd.train.adapt import adapt_checkpoint

    _check_out(args.workdir)
    seq, default_offsets = _open(args)
    print(f"{seq}: {len(seq)} frames (images and poses only: no depth file is read)")
    check_out_folder(args.workdir, seq, "--workdir")
    check_writable(args.workdir, "--workdir")
    keyframes = parse_keyframes(args.keyframes or "::5", len(seq))
    if args.size:
        check_working_size(args.size, seq[keyframes[0]].image.shape[:2], "--size")
    policy, offsets, depth = _views(args, seq, default_offsets, tuple(args.size or (240, 320)))
    planned = plan_views(seq, keyframes, policy, offsets, args.views, depth, ratio=args.baseline_ratio)
    summary = adapt_checkpoint(seq, planned, args.checkpoint, args.workdir, _adapt_settings(args, args.steps),
                               size=args.size, flow=args.flow)
    t = summary["timings"]
    print(f"adapted run in {args.workdir} ({summary['keyframes']} keyframes, {summary['steps']} steps, "
          f"{t['train_s']:.0f} s); use it as --checkpoint {args.workdir}")
    return 0


def _add_adapt_arguments(p: argparse.ArgumentParser, steps: bool) -> None:
    g = p.add_argument_group("self-supervised adaptation (images and poses only)")
    if steps:
        g.add_argument("--steps", type=int, default=300, help="fine-tuning steps (default 300; more continue "
                                                             "a finished adaptation)")
    g.add_argument("--batch-size", type=int, default=4)
    g.add_argument("--crop", type=int, nargs=2, metavar=("H", "W"), default=(128, 160),
                   help="random keyframe windows per example (default 128 160; 0 0: whole keyframes)")
    g.add_argument("--lr", type=float, default=1e-4, help="Adam's learning rate (constant)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--self-label", type=float, default=0.0, metavar="W",
                   help="weight of the triangulation's confident pixels as labels (default 0: off; "
                        "beside the photometric loss they made the depth worse where measured)")
    g.add_argument("--photometric", type=float, default=1.0, metavar="W",
                   help="weight of the views' SSIM + L1 reprojection (0: off)")
    g.add_argument("--smoothness", type=float, default=0.0, metavar="W",
                   help="weight of the edge-aware smoothness (default 0: off; Monodepth2 uses 1e-3)")
    g.add_argument("--tau", type=float, help="self-labels: relative error at most this (default: the "
                                             "checkpoint's triangulation gate, else 0.2)")
    g.add_argument("--self-label-sigma", action="store_true",
                   help="the self-labels train sigma too, through the checkpoint's Laplace loss (default: "
                        "the depth only; sigma then learns the labels' agreement, overconfident)")
    g.add_argument("--calibrate-every", type=int, default=0, metavar="N",
                   help="hold every N-th keyframe out to refit sigma's scale on its self-labels (default "
                        "0: keep the checkpoint's scale; the refit is overconfident, see the docs)")
    g.add_argument("--kill-at-step", type=int, default=-1, help=argparse.SUPPRESS)  # tests of resumption


def _intrinsics_tuple(args) -> tuple[float, float, float, float] | None:
    """(fx, fy, cx, cy) from --intrinsics FILE or --fx --fy --cx --cy, or None."""
    from jaxmvd.data.readers import load_intrinsics

    given = [getattr(args, n, None) for n in ("fx", "fy", "cx", "cy")]
    if any(v is not None for v in given):
        if not all(v is not None for v in given):
            raise SystemExit("error: --fx --fy --cx --cy go together (all four)")
        if getattr(args, "intrinsics", None) is not None:
            raise SystemExit("error: give --intrinsics FILE or --fx --fy --cx --cy, not both")
        return tuple(float(v) for v in given)
    if getattr(args, "intrinsics", None) is None:
        return None
    K = load_intrinsics(args.intrinsics)
    return (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


def _poses_settings(args):
    from jaxmvd.sfm import PosesSettings

    scale_from = None
    if args.scale_from:
        a, b, metres = args.scale_from
        try:
            metres = float(metres)
        except ValueError:
            raise SystemExit(f"error: --scale-from A B METRES: {metres!r} is not a number of "
                             "metres") from None
        scale_from = (a, b, metres)
    return PosesSettings(every=args.every, min_motion=args.min_motion, intrinsics=_intrinsics_tuple(args),
                         keep_largest=args.keep_largest, scale_from=scale_from,
                         scale_depth=tuple(args.scale_depth) if args.scale_depth else None,
                         overlap=args.overlap, max_features=args.max_features)


def cmd_poses(args) -> int:
    from jaxmvd.inference.outputs import check_writable
    from jaxmvd.sfm import reconstruct_sequence

    source = Path(args.source)
    if not source.exists():
        raise SystemExit(f"error: {source} does not exist (a folder of images or a video file)")
    check_writable(args.out)
    record = reconstruct_sequence(source, args.out, _poses_settings(args))
    print(f"use it as a sequence: jaxmvd predict {args.out} --checkpoint RUN --out OUT "
          f"({record['scale']})")
    return 0


def _add_poses_arguments(p: argparse.ArgumentParser, flags_only: bool = False) -> None:
    g = p.add_argument_group("poses by structure from motion (pycolmap: pip install 'jaxmvd[sfm]')")
    if not flags_only:
        for name in ("fx", "fy", "cx", "cy"):
            g.add_argument(f"--{name}", type=float,
                           help="the camera's intrinsics, pixels of the images (all four)")
        g.add_argument("--intrinsics", type=Path,
                       help="a text file with a 3x3 K (or fx fy cx cy) for the images; default: estimated")
    g.add_argument("--every", type=int, metavar="N", help="keep every N-th frame (default: every image of a "
                   "folder; a video's frames are chosen by motion)")
    g.add_argument("--min-motion", type=float, metavar="F",
                   help="keep a frame when it moved this share of the image width from the last kept one "
                        "(default for a video: 0.02)")
    g.add_argument("--keep-largest", action="store_true",
                   help="a reconstruction split in parts: keep the largest (default: refuse, naming "
                        "the parts)")
    g.add_argument("--scale-from", nargs=3, metavar=("A", "B", "METRES"),
                   help="frames A and B (names) whose cameras are METRES apart: depth and sigma in metres")
    g.add_argument("--scale-depth", nargs=2, metavar=("FRAME", "FILE"),
                   help="a metric depth map of one frame (16-bit PNG in mm, or .npy in m) sets the scale")
    g.add_argument("--overlap", type=int, default=20, help="sequential matching: each frame with the next N")
    g.add_argument("--max-features", type=int, default=2048, help="SIFT features per frame")


def cmd_convert(args) -> int:
    if args.raft is None and args.drn is None:
        raise SystemExit("error: give --raft PTH and/or --drn CKPT")
    from jaxmvd.models.raft import convert_pth_to_orbax

    out = Path(args.out).resolve()
    raft_dir = None
    if args.raft is not None:
        raft_dir = convert_pth_to_orbax(args.raft, out / "raft" if args.drn else out, args.raft_variant)
        print(f"RAFT ({args.raft_variant}) -> {raft_dir}")
    if args.drn is not None:
        from jaxmvd.inference.convert import convert_reference_drn

        workdir = convert_reference_drn(args.drn, out, raft_dir, args.raft_variant, args.normals)
        print(f"reference DRN -> {workdir} (use --checkpoint {workdir})")
    return 0


def _forward(module: str, argv: list[str], prog: str) -> int:
    """Run an experiments/ script as if called directly."""
    sys.argv = [prog, *argv]
    try:
        runpy.run_module(module, run_name="__main__")
    except SystemExit as exit_:
        return int(exit_.code or 0) if not isinstance(exit_.code, str) else 1
    return 0


def cmd_synth(args) -> int:
    from jaxmvd.data.synthetic import load_textures, write_dataset

    textures = load_textures(args.textures) if args.textures else ()
    splits = write_dataset(args.dir, args.scenes, args.frames, tuple(args.size), args.seed,
                           progress=not args.no_progress, textures=textures)
    looks = f", textured with {len(textures)} photographs of {args.textures}" if textures else ""
    print(f"{args.dir}: {args.scenes} scenes of {args.frames} frames at {args.size[0]}x{args.size[1]}{looks} "
          f"({', '.join(f'{k} {len(v)}' for k, v in splits.items())}); train on it with "
          f"--config.data.train=dataset:{args.dir}:train")
    return 0


def _load_config(name_or_file: str) -> dict:
    """A training config (experiments/configs NAME, or a file) as a dict."""
    import importlib
    import importlib.util

    path = Path(name_or_file)
    if path.is_file():
        spec = importlib.util.spec_from_file_location("jaxmvd_config", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    else:
        module = importlib.import_module(f"experiments.configs.{name_or_file}")
    return module.get_config().to_dict()


def cmd_prepare(args) -> int:
    import os

    from jaxmvd.train.prepare import prepare
    from jaxmvd.train.settings import settings_from_dict

    config = _load_config(args.config)
    config["data"].update(train=f"dataset:{args.dataset}:{args.split or ''}:{args.stride}", eval="")
    if args.size:
        config["data"]["size"] = tuple(args.size)
    if args.flow:
        config["data"]["flow"] = args.flow
    d = settings_from_dict(config).data
    raft = None
    if d.flow.startswith("raft"):
        if args.raft_weights is None:
            raise ValueError(f"--flow {d.flow} needs --raft-weights")
        from jaxmvd.models import RAFT
        from jaxmvd.models.raft import load_orbax_variables
        from jaxmvd.pipeline.flow import RaftFlow

        raft = RaftFlow(RAFT(args.raft_variant), load_orbax_variables(args.raft_weights, args.raft_variant),
                        args.raft_iters)
    env = os.environ
    index = args.process_index if args.process_index is not None else int(env.get("JAX_PROCESS_ID", 0))
    count = args.process_count if args.process_count is not None else int(env.get("JAX_NUM_PROCESSES", 1))
    if not 0 <= index < count:
        raise ValueError(f"process index {index} is not in [0, {count})")
    summary = prepare(d.train, d, args.out, raft=raft, strict=args.strict, progress=not args.no_progress,
                      process_index=index, process_count=count)
    print(summary)
    return 0


POLICIES = ("fixed", "adaptive", "baseline")
POLICY_HELP = ("how views are chosen; default: fixed offsets for a catalogue sequence or with --offsets, "
               "else baseline (from the poses: baseline / scene depth near a target, the scene depth "
               "estimated from the images)")


def baseline_ratio_arg(text: str) -> float | str:
    """An argparse type for --baseline-ratio: 'auto' or a finite number > 0."""
    if text == "auto":
        return text
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"a baseline ratio must be finite and > 0, got {text}")
    return value


def _add_ratio_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--baseline-ratio", type=baseline_ratio_arg, default="auto", metavar="R",
                   help="baseline policy: the views' target camera distance over the scene depth, or "
                        "'auto' (the default): the candidate from 0.007 to 0.04 whose views leave the "
                        "most usable pixels (a consistent DIS flow passing the gate's test) on a few "
                        f"probe keyframes; {BASELINE_RATIO:g} is the best single number measured")


def _add_keyframe_arguments(p: argparse.ArgumentParser, keyframes_default: str) -> None:
    """The keyframes, their views, the working size and the flow: predict's and adapt's alike."""
    p.add_argument("--keyframes", help=KEYFRAMES_HELP + keyframes_default)
    p.add_argument("--views", type=int, default=4, help="views per keyframe (adaptive and baseline policies)")
    p.add_argument("--policy", default=None, choices=POLICIES, help=POLICY_HELP)
    p.add_argument("--offsets", type=int, nargs="+", help="fixed-policy offsets (default: per sequence)")
    _add_ratio_argument(p)
    p.add_argument("--size", type=int, nargs=2, metavar=("H", "W"),
                   help="working size (default: the checkpoint's)")
    p.add_argument("--flow", choices=("raft", "raft_flip", "dis", "dis_rot"),
                   help="default: the checkpoint's (dis_rot: DIS on rotation-compensated views)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxmvd", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("check", help="pose, intrinsics and depth-scale checks of a sequence",
                       description="Reproject a few keyframe pairs under the poses as given, inverted "
                                   "and with transposed rotations; check K against the image size and "
                                   "the depth's scale. Exit status 1 when a problem is found.")
    _add_sequence_arguments(p)
    p.add_argument("--offsets", type=int, nargs="+", help="view offsets of the checked pairs")
    p.add_argument("--policy", default=None, choices=POLICIES, help=POLICY_HELP)
    p.add_argument("--views", type=int, default=4, help="views per keyframe (adaptive and baseline policies)")
    _add_ratio_argument(p)
    p.add_argument("--strict", action="store_true",
                   help="frames that lack a file or a finite pose are an error (default: left out, warned)")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("predict", help="depth, uncertainty and a fused point cloud for a sequence",
                       description="Refined depth (PNG mm, NPY m), uncertainty (NPY, PNG), panels, a fused "
                                   "PLY and summary.json per run. Re-running skips finished keyframes.")
    _add_sequence_arguments(p)
    p.add_argument("--checkpoint", type=Path, required=True, action="append",
                   help="a training WORKDIR (or `jaxmvd convert` output); repeated: the checkpoints' deep "
                        "ensemble (mean depth, the mixture's variance as sigma)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    _add_keyframe_arguments(p, "; default ::5")
    p.add_argument("--raft-weights", type=Path, help="RAFT weights (orbax folder from `jaxmvd convert`)")
    p.add_argument("--raft-variant", default="large", choices=("large", "small"))
    p.add_argument("--raft-iters", type=int, default=12)
    p.add_argument("--max-sigma", type=_positive_metres,
                   help="drop points with predicted sigma above this (metres) from the PLY")
    p.add_argument("--no-calibration", action="store_true",
                   help="the raw predicted sigma, without the checkpoint's post-hoc scale (fitted on "
                        "held-out training frames after training)")
    p.add_argument("--keep-triangulation", type=float, metavar="TAU",
                   help="keep the triangulated depth where its own relative error residual / "
                        "(sqrt_hessian * depth) is at most TAU (default: the checkpoint's; 0: off)")
    p.add_argument("--strict", action="store_true",
                   help="stop when the checks find a problem; frames that lack a file or a finite pose "
                        "are an error (default: left out, warned)")
    p.add_argument("--no-check", action="store_true", help="skip the checks")
    p.add_argument("--no-panels", action="store_true", help="no per-keyframe figure (faster)")
    p.add_argument("--no-progress", action="store_true")
    _add_mesh_arguments(p)
    p.add_argument("--poses", choices=("given", "sfm"), default="given",
                   help="sfm: SEQUENCE is a folder of images or a video without poses; `jaxmvd poses` runs "
                        "first into OUT/poses (its options below), then predict on it")
    _add_poses_arguments(p, flags_only=True)
    p.add_argument("--adapt", type=int, nargs="?", const=300, metavar="STEPS",
                   help="first adapt the checkpoint to this sequence without its depth (`jaxmvd adapt`, "
                        "STEPS default 300) into OUT/adapted, then predict with it")
    _add_adapt_arguments(p, steps=False)
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("adapt", help="fine-tune a checkpoint on a sequence's own images and poses (no depth)",
                       description="Self-supervised adaptation of a run's DRN to one posed sequence: the "
                                   "triangulation's confident pixels as labels, the views' photometric "
                                   "reprojection and edge-aware smoothness. No depth file is read. Writes a "
                                   "run folder that --checkpoint accepts; an interrupted run resumes.")
    _add_sequence_arguments(p)
    p.add_argument("--checkpoint", type=Path, required=True, help="the run to adapt (a training WORKDIR)")
    p.add_argument("--workdir", type=Path, required=True, help="the adapted run's folder")
    _add_keyframe_arguments(p, "; default ::5 (as predict)")
    p.add_argument("--strict", action="store_true",
                   help="frames that lack a file or a finite pose are an error")
    p.add_argument("--no-progress", action="store_true")
    _add_adapt_arguments(p, steps=True)
    p.set_defaults(func=cmd_adapt)

    p = sub.add_parser("fuse", help="predict, then fuse the depth maps into a mesh (= predict --mesh)",
                       description="Everything `predict` writes, then OUT/mesh.ply: the keyframes' depth "
                                   "maps integrated into a TSDF volume (sigma-weighted by default) and "
                                   "meshed by marching cubes. Takes predict's arguments.",
                       add_help=False)
    p.set_defaults(func=None)

    p = sub.add_parser("poses", help="camera poses for a folder of images or a video (structure from motion)",
                       description="COLMAP's incremental structure from motion (pycolmap): SIFT, sequential "
                                   "matching, mapping. Writes OUT as a COLMAP text model that every command "
                                   "opens (OUT/images, OUT/sparse/0, OUT/jaxmvd_poses.json). The poses are "
                                   "in the reconstruction's units unless --scale-from or --scale-depth set "
                                   "metres.")
    p.add_argument("source", help="a folder of images (in name order) or a video file")
    p.add_argument("--out", type=Path, required=True, help="the sequence folder to write")
    _add_poses_arguments(p)
    p.set_defaults(func=cmd_poses)

    p = sub.add_parser("convert", help="official PyTorch RAFT / reference DRN checkpoints -> orbax",
                       description="--raft PTH: princeton-vl, torchvision or the reference's raft.ckpt. "
                                   "--drn CKPT: the reference's drn.ckpt, written as a WORKDIR that "
                                   "--checkpoint accepts (with the RAFT, when both are given). Needs torch.")
    p.add_argument("--raft", type=Path)
    p.add_argument("--raft-variant", default="large", choices=("large", "small"))
    p.add_argument("--drn", type=Path)
    p.add_argument("--normals", default="tri_depth", choices=("tri_depth", "constant"),
                   help="normal source recorded for the converted DRN (the reference used a learned net)")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("synth", help="a procedural dataset of many scenes (ScanNet export layout)",
                       description="Textured rooms with objects, smooth random trajectories, exact depth "
                                   "and poses: DIR/sceneNNNN_00/{color,depth,pose,intrinsic} and "
                                   "DIR/splits/{train,val,test}.txt. Re-running continues an interrupted "
                                   "call.")
    p.add_argument("dir", type=Path)
    p.add_argument("--scenes", type=int, required=True)
    p.add_argument("--frames", type=int, required=True, help="frames per scene")
    p.add_argument("--size", type=int, nargs=2, metavar=("H", "W"), default=(240, 320))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--textures", metavar="RANGES",
                   help="texture the surfaces with photographs from these frame ranges (e.g. "
                        "hololens_dvmvs:0:140; take training frames only); default: value noise")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("prepare", help="a dataset's training cache (array_record shards), resumable",
                       description="Keyframes, views, flow, triangulation and normals of every scene of a "
                                   "split, written as array_record shards under OUT/KEY (KEY: a hash of "
                                   "the settings). Data settings come from a training config, so that "
                                   "the run finds the cache; a killed prepare continues where it stopped.")
    p.add_argument("dataset", help="dataset root (one folder per scene, optional split lists)")
    p.add_argument("--split", help="split (splits/SPLIT.txt or scannetv2_SPLIT.txt); default every scene")
    p.add_argument("--stride", type=int, default=1, help="every STRIDE-th frame of a scene is a keyframe")
    p.add_argument("--out", type=Path, required=True, help="cache folder")
    p.add_argument("--config", default="default", help="training config (name or file) for the data settings")
    p.add_argument("--size", type=int, nargs=2, metavar=("H", "W"), help="default: the config's")
    p.add_argument("--flow", choices=("gt", "dis", "dis_rot", "raft", "raft_flip"),
                   help="default: the config's")
    p.add_argument("--raft-weights", type=Path, help="RAFT weights (orbax) for --flow raft / raft_flip")
    p.add_argument("--raft-variant", default="large", choices=("large", "small"))
    p.add_argument("--raft-iters", type=int, default=12)
    p.add_argument("--process-index", type=int, help="this process's share ($JAX_PROCESS_ID or 0)")
    p.add_argument("--process-count", type=int, help="processes sharing the scenes ($JAX_NUM_PROCESSES or 1)")
    p.add_argument("--strict", action="store_true", help="stop at the first scene that fails (default: skip)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_prepare)

    for name, module, what in (("train", "experiments.train", "python experiments/train.py"),
                               ("evaluate", "experiments.evaluate", "python experiments/evaluate.py")):
        p = sub.add_parser(name, help=f"the same as {what} (arguments passed on; --help there)",
                           add_help=False)
        p.set_defaults(func=None, module=module, prog=f"jaxmvd {name}")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if argv and argv[0] == "fuse":  # predict with the mesh on
        argv = ["predict", "--mesh", *argv[1:]]
    if argv and argv[0] in ("train", "evaluate"):
        module = {"train": "experiments.train", "evaluate": "experiments.evaluate"}[argv[0]]
        return _forward(module, argv[1:], f"jaxmvd {argv[0]}")
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (OSError, ValueError) as err:  # OSError: a full disk, a folder that cannot be written
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
