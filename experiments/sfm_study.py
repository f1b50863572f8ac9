"""Depth from images alone: poses by structure from motion (`jaxmvd poses`, pycolmap) on the shared
sequences' images (their poses and depth never read by the pose step), compared with the given
poses, and the refined depth and sigma with each.

    python experiments/sfm_study.py --checkpoint runs/default --json docs/results/sfm.json

Per sequence: registration rate, seconds per frame, ATE after Sim(3) (RMSE and % of the path
length; `jaxmvd.sfm.trajectory_error`), the median error of consecutive relative rotations; with
`--no-k` also a run where the reconstruction estimates the focal length (its error against the
known one). Depth: the checkpoint on the same keyframes and views with the given poses and with
the reconstructed ones (aligned by the Sim(3), so metric), the paper's protocol. The SUN3D pairs:
two-view reconstructions, their relative rotation and translation-direction errors, and DPSNet's
protocol with the pair's poses scaled to the given baseline.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
import warnings
from pathlib import Path

import numpy as np

SEQUENCES = {  # name: (keyframes of the depth comparison, fixed offsets)
    "embedded": ("150:200:5", (-2, -1, 1, 2)),
    "hololens_dvmvs": ("150:200:5", (-2, -1, 1, 2)),
    "7scenes_redkitchen": ("400:500:5", (-6, -3, 3, 6)),
}


def _intrinsics(seq):
    K = seq.intrinsics[0]
    return (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


def depth_rows(seq, indices, aligned, keyframes: str, offsets, member, size) -> dict:
    """{"given": summary, "sfm": summary} of the refined depth on the registered frames, the same
    keyframes and views, with the given and with the reconstructed poses."""
    from jaxmvd.data.keyframes import parse_keyframes
    from jaxmvd.evaluation.refined import run_keyframes, summarize
    from jaxmvd.studies.sfm import with_poses

    out = {}
    for name, poses in (("given", seq.cam_to_world[indices]), ("sfm", aligned)):
        sub = with_poses(seq, indices, poses)
        wanted = set(parse_keyframes(keyframes, len(seq)))
        margin = max(abs(o) for o in offsets)
        keys = [i for i, k in enumerate(indices) if k in wanted and margin <= i < len(sub) - margin]
        res = run_keyframes(name, None, size=size, policy="fixed", offsets=offsets, num_views=len(offsets),
                            flow=member.flow, baseline=member.meta["baseline"], refiner=member.refiner(False),
                            sigma_relative=member.sigma_relative, keyframes=keys, opened=(sub, offsets),
                            sigma_scale=member.sigma_scale, progress=False)
        s = summarize(res)
        out[name] = {"keyframes": len(keys),
                     # sc_inv: the scale-invariant log error, blind to a keyframe's own scale (drift)
                     "refined": {k: s["refined"][k] for k in ("abs_rel", "rmse", "delta_1.25", "sc_inv")},
                     "triangulated": {k: s["triangulated"][k] for k in ("abs_rel", "rmse")},
                     "sigma_coverage_90": s["uncertainty"]["calibration"]["coverage"]["90"]}
    g, f = out["given"]["refined"]["abs_rel"], out["sfm"]["refined"]["abs_rel"]
    out["abs_rel_ratio"] = f / g
    out["coverage_points"] = out["sfm"]["sigma_coverage_90"] - out["given"]["sigma_coverage_90"]
    return out


def sequence_rows(name, member, args, log) -> dict:
    from jaxmvd.data.catalog import open_named
    from jaxmvd.sfm import PosesSettings
    from jaxmvd.studies.sfm import reconstruct_study

    seq, _ = open_named(name)
    keyframes, offsets = SEQUENCES[name]
    row = {"frames": len(seq), "image_size": list(seq[0].image.shape[:2])}
    study = reconstruct_study(seq, PosesSettings(intrinsics=_intrinsics(seq), keep_largest=True), log=log)
    row.update(registration_rate=study["registration_rate"], seconds_per_frame=study["seconds_per_frame"],
               trajectory=study["trajectory"], seconds=study["record"]["seconds"],
               unregistered=study["record"]["unregistered"])
    tr = study["trajectory"]
    log(f"{name}: {100 * study['registration_rate']:.1f} % registered, ATE {tr['ate_rmse']:.4f} m "
        f"({tr['ate_pct_of_path']:.2f} % of {tr['path_length']:.2f} m), {study['seconds_per_frame']:.2f} s "
        "per frame")
    if member is not None:
        d = row["depth"] = depth_rows(seq, study["indices"], study["aligned"], keyframes, offsets, member,
                                      args.size)
        log(f"  refined abs_rel given {d['given']['refined']['abs_rel']:.4f}, sfm "
            f"{d['sfm']['refined']['abs_rel']:.4f} ({d['abs_rel_ratio']:.3f}x); sigma 90 % covers "
            f"{d['given']['sigma_coverage_90']:.1f} / {d['sfm']['sigma_coverage_90']:.1f} %")
    if name in args.no_k:
        free = reconstruct_study(seq, PosesSettings(keep_largest=True), log=log)
        K = np.asarray(free["record"]["camera"]["K"])
        true = seq.intrinsics[0]
        row["estimated_camera"] = {
            "fx": float(K[0, 0]), "true_fx": float(true[0, 0]), "true_fy": float(true[1, 1]),
            "focal_error_pct": float(100 * (K[0, 0] / np.sqrt(true[0, 0] * true[1, 1]) - 1)),
            "registration_rate": free["registration_rate"], "trajectory": free["trajectory"],
            "seconds_per_frame": free["seconds_per_frame"]}
        log(f"  focal estimated {K[0, 0]:.1f} (known {true[0, 0]:.1f} / {true[1, 1]:.1f}), ATE "
            f"{free['trajectory']['ate_pct_of_path']:.2f} % of the path")
    return row


def pairs_rows(root: Path, member, args, log) -> dict:
    """The SUN3D pairs: two-view reconstructions, then DPSNet's protocol with their poses."""
    from jaxmvd.data import open_sequence
    from jaxmvd.data.dataset import list_scenes
    from jaxmvd.evaluation.benchmark import evaluate_split
    from jaxmvd.sfm import PosesSettings
    from jaxmvd.studies.sfm import reconstruct_study, with_poses

    pairs, rebuilt, given, failed, seconds = [], [], [], [], []
    for folder in list_scenes(root, args.pairs_split):
        seq = open_sequence(folder)
        try:
            study = reconstruct_study(seq, PosesSettings(intrinsics=_intrinsics(seq), keep_largest=True),
                                      log=lambda *a: None)
        except ValueError as err:
            failed.append(f"{folder.name}: {err}")
            continue
        seconds.append(study["seconds_per_frame"])
        if study["registration_rate"] < 1:
            failed.append(f"{folder.name}: {len(study['indices'])} of 2 frames registered")
            continue
        pairs.append({"pair": folder.name, **study["trajectory"]})
        rebuilt.append(with_poses(seq, [0, 1], study["aligned"]))
        given.append(seq)
    row = {"pairs": len(pairs) + len(failed), "registered": len(pairs), "failed": failed,
           "seconds_per_frame": float(np.median(seconds)) if seconds else None,
           "rotation_deg_median": float(np.median([p["rotation_deg"] for p in pairs])) if pairs else None,
           "translation_direction_deg_median": (
               float(np.median([p["translation_direction_deg"] for p in pairs])) if pairs else None),
           "per_pair": pairs}
    log(f"SUN3D pairs: {len(pairs)} of {row['pairs']} reconstructed; relative rotation error median "
        f"{row['rotation_deg_median']} deg, translation direction "
        f"{row['translation_direction_deg_median']} deg")
    if member is not None and pairs:
        kw = dict(size=tuple(args.size), flow=member.flow, baseline=member.meta["baseline"],
                  refiner=member.refiner(False), sigma_relative=member.sigma_relative,
                  sigma_scale=member.sigma_scale, progress=False, log=lambda *a: None)
        for name, seqs in (("given", given), ("sfm", rebuilt)):
            pooled = evaluate_split(seqs, **kw)["pooled"]
            row[f"depth_{name}"] = {r: {k: pooled[r][k] for k in ("abs_rel", "delta_1.25", "coverage", "n")}
                                    for r in ("triangulated", "refined")}
            row[f"depth_{name}"]["sigma_coverage_90"] = pooled["uncertainty"]["coverage"]["90"]
        log(f"  refined abs_rel given {row['depth_given']['refined']['abs_rel']:.4f}, sfm "
            f"{row['depth_sfm']['refined']['abs_rel']:.4f}")
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, help="a run to score the depth with (default: poses only)")
    parser.add_argument("--sequences", nargs="*", default=list(SEQUENCES), choices=list(SEQUENCES))
    parser.add_argument("--no-k", nargs="*", default=["embedded", "7scenes_redkitchen"],
                        help="sequences also reconstructed with the focal length estimated")
    parser.add_argument("--pairs", type=Path,
                        help="a DeMoN root (e.g. the SUN3D split) to reconstruct pair by pair")
    parser.add_argument("--pairs-split", default="sun3d")
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    warnings.filterwarnings("ignore", category=UserWarning)
    member = None
    if args.checkpoint:
        from jaxmvd.inference.load import load_members

        member = load_members([args.checkpoint], size=tuple(args.size))[0]
    results, t = {}, time.perf_counter()

    def save():  # after each part: a long study that fails later keeps what it measured
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({**results, "seconds": time.perf_counter() - t}, indent=1,
                                            default=float) + "\n")

    log = functools.partial(print, flush=True)
    for name in args.sequences:
        results[name] = sequence_rows(name, member, args, log)
        save()
    if args.pairs:
        results["sun3d_pairs"] = pairs_rows(args.pairs, member, args, log)
        save()
    if args.json:
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
