"""Checks of a user's sequence before the heavy work: pose convention, intrinsics, depth scale.

Wrong poses and intrinsics do not crash anything: they give plausible-looking, wrong depth. So
before predicting, a few keyframe pairs are reprojected under the poses as given and under the
usual mistakes, and the numbers are printed:

- `as given`: T_{view<-key} = inv(T_view) T_key from camera-to-world poses (the convention);
- `inverted`: the files hold world-to-camera matrices (pass `--pose-convention world_to_cam`);
- `transposed R`: the rotation block was written transposed (row- vs column-major).

Per pair and hypothesis, with the keyframe's depth (GT) when the sequence has it:
photometric = mean |RGB| error of the view warped into the keyframe; geometric = median
|z - d_view| / d_view of keyframe points reprojected into the view's depth map. Without depth,
epipolar = median Sampson distance (pixels) of DIS flow matches to the hypothesis' epipolar
geometry. A hypothesis other than `as given` that fits clearly better (error below
`BETTER_RATIO` times the given one's on most pairs) is reported as a problem, as are intrinsics
that do not fit the image size and depth at an implausible scale.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxmvd.data.reprojection import geometric, photometric
from jaxmvd.data.sample import prepare_frame
from jaxmvd.geometry import select_frames
from jaxmvd.pipeline.flow import dis_flow  # the pipeline's DIS settings

BETTER_RATIO = 0.7  # another pose hypothesis must beat the given one by 30 % to be flagged
PRINCIPAL_POINT_RANGE = (0.3, 0.7)  # cx / W and cy / H of any ordinary camera
FOV_RANGE_DEG = (20.0, 150.0)  # horizontal field of view
# Metres: a plausible median depth for this pipeline (it triangulates and refines within
# 0.1-10 m, as the reference); beyond, the depth scale is wrong or the scene is out of range.
DEPTH_MEDIAN_RANGE = (0.2, 10.0)
POOR_FIT = {"geometric": 0.05, "epipolar": 2.0}  # median error of poses that do not explain the data
# The largest baseline of a keyframe's views over its scene depth below this: too little parallax
# for a useful triangulation. 30 Hz offsets -2..2 at 3.4 m give 0.003-0.009 (triangulation RMSE
# 4.3x that of views 10-20 frames away); the HoloLens sample's -2..2 give about 0.06.
MIN_BASELINE_RATIO = 0.01  # the lower end of the baseline policy's band (BASELINE_RATIO / BASELINE_BAND)
ZERO_BASELINE = 1e-6  # baseline / scene depth: the same camera centre, up to the poses' text round-off
DEPTH_FACTORS = (10.0, 0.1)  # depth-scale hypotheses: cm read as mm, mm read as 0.1 mm


def repeated_poses(cam_to_world, names) -> list[str]:
    """Runs of consecutive frames with one and the same pose, as "first..last (count)"."""
    same = [np.array_equal(a, b) for a, b in zip(cam_to_world[:-1], cam_to_world[1:])]
    runs, start = [], None
    for i, s in enumerate(same + [False]):
        if s and start is None:
            start = i
        elif not s and start is not None:
            runs.append(f"{names[start]}..{names[i]} ({i - start + 1} frames)")
            start = None
    return runs


def _transposed(pose: np.ndarray) -> np.ndarray:
    out = pose.copy()
    out[..., :3, :3] = np.swapaxes(pose[..., :3, :3], -1, -2)
    return out


HYPOTHESES = {
    "as given": lambda poses: poses,
    "inverted": lambda poses: np.linalg.inv(poses),
    "transposed R": _transposed,
}
ADVICE = {
    "inverted": "the poses look inverted (world-to-camera): pass --pose-convention world_to_cam",
    "transposed R": "the rotations look transposed: write each pose's 3x3 rotation block transposed "
                    "(row-major vs column-major)",
}


def epipolar(image_key, image_view, K, rel) -> float:
    """Median Sampson distance (pixels) of DIS flow matches under the pose's essential matrix."""
    flow = dis_flow(image_key, image_view)
    height, width = flow.shape[:2]
    v, u = np.mgrid[0:height:4, 0:width:4]
    x1 = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    x2 = x1 + np.concatenate([flow[v, u].reshape(-1, 2).T, np.zeros((1, u.size))])
    t = rel[:3, 3]
    if np.linalg.norm(t) < 1e-6:  # guard: no baseline, no epipolar geometry to test
        return float("nan")
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ (tx @ rel[:3, :3]) @ Kinv
    Fx1, Ftx2 = F @ x1, F.T @ x2
    num = np.sum(x2 * Fx1, axis=0) ** 2
    den = Fx1[0] ** 2 + Fx1[1] ** 2 + Ftx2[0] ** 2 + Ftx2[1] ** 2
    return float(np.median(np.sqrt(num / np.maximum(den, 1e-12))))


@dataclass
class CheckReport:
    """The numbers of `check_sequence` and the problems they point to."""

    sequence: str
    image_size: tuple[int, int]
    K: np.ndarray
    pairs: list[tuple[int, int]]
    measure: str  # "photometric+geometric" or "epipolar"
    errors: dict[str, list[dict]] = field(default_factory=dict)  # hypothesis -> per pair
    median_depth: float | None = None
    problems: list[str] = field(default_factory=list)
    # keyframe -> (scene depth in metres, its source, baseline / depth of each view)
    parallax: dict[int, tuple[float, str, list[float]]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def format(self) -> str:
        h, w = self.image_size
        K = self.K
        lines = [f"check {self.sequence}: {w}x{h} images, fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} "
                 f"cx {K[0, 2]:.1f} cy {K[1, 2]:.1f} "
                 f"(horizontal FOV {np.degrees(2 * np.arctan(w / (2 * K[0, 0]))):.0f} deg)"]
        if self.median_depth is not None:
            lines.append(f"median GT depth {self.median_depth:.2f} m")
        keys = list(next(iter(self.errors.values()))[0]) if self.pairs else []
        lines.append(f"pose hypotheses on {len(self.pairs)} pairs ({self.measure}; lower is better):")
        lines.append("  pair        " + "".join(f"{name:>26}" for name in self.errors))
        for i, (ref, view) in enumerate(self.pairs):
            cells = "".join(f"{' / '.join(_fmt(self.errors[n][i][k]) for k in keys):>26}"
                            for n in self.errors)
            lines.append(f"  {ref:>4}->{view:<5} {cells}")
        lines.append("  (" + " / ".join(keys) + ")")
        if self.parallax:
            lines.append("views' baseline / scene depth per keyframe (more parallax, better triangulation):")
            for ref, (depth, source, ratios) in self.parallax.items():
                lines.append(f"  {ref:>4}: " + ", ".join(f"{r:.3f}" for r in ratios)
                             + f"  (scene depth {depth:.2f} m, {source})")
        lines += [f"WARNING: {w}" for w in self.warnings]
        lines += [f"PROBLEM: {p}" for p in self.problems] or ["no problem found"]
        return "\n".join(lines)


def _clearly_lower(a: float, b: float) -> bool:
    """a is an error clearly (BETTER_RATIO) below b, or finite where b is not."""
    return bool(np.isfinite(a) and (not np.isfinite(b) or a < BETTER_RATIO * b))


def _fmt(x: float) -> str:
    return "inf" if not np.isfinite(x) else (f"{x:.3f}" if x < 1 else f"{x:.1f}")


def check_intrinsics_fit(K: np.ndarray, size: tuple[int, int]) -> list[str]:
    """Problems of a K for images of size (H, W): principal point off-centre, implausible FOV."""
    height, width = size
    problems = []
    cx, cy = K[0, 2] / width, K[1, 2] / height
    lo, hi = PRINCIPAL_POINT_RANGE
    if not (lo <= cx <= hi and lo <= cy <= hi):
        guess = f"{2 * K[0, 2] + 1:.0f}x{2 * K[1, 2] + 1:.0f}"
        problems.append(f"the principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is far from the centre of "
                        f"the {width}x{height} images: K looks like it belongs to images of about "
                        f"{guess}; scale K to the image size or pass the right --intrinsics")
    fov = np.degrees(2 * np.arctan(width / (2 * K[0, 0])))
    if not FOV_RANGE_DEG[0] <= fov <= FOV_RANGE_DEG[1]:
        problems.append(f"fx = {K[0, 0]:.1f} gives a {fov:.0f} deg horizontal field of view for "
                        f"{width} px wide images; intrinsics for another resolution?")
    if abs(K[0, 0] / K[1, 1] - 1) > 0.2:
        problems.append(f"fx / fy = {K[0, 0] / K[1, 1]:.2f}: non-square pixels, or fx and fy for "
                        "different image sizes")
    return problems


def _check_parallax(report: CheckReport, seq, refs, views_of, offsets, size, prepared: dict,
                    min_ratio: float = MIN_BASELINE_RATIO) -> None:
    """Each checked keyframe's views (the fixed offsets) as baseline / scene depth; a warning
    naming the keyframes whose largest ratio is below `min_ratio`. The scene depth is the
    median GT depth, or without GT the keyframe's scale from a scale-free DIS triangulation
    (`jaxmvd.geometry.keyframe_scale`)."""
    from jaxmvd.data.sample import build_sample
    from jaxmvd.geometry import keyframe_scale
    from jaxmvd.pipeline.flow import compute_flows

    low = []
    for ref in refs:
        try:
            views = views_of(ref)
        except IndexError:
            continue
        if not views:
            continue
        depth = prepared.get(ref, (None, None, None))[2]
        if depth is not None and (depth > 0).any():
            scene, source = float(np.median(depth[depth > 0])), "median GT depth"
        else:
            sample = build_sample(seq, ref, views, size)
            flows, valid = compute_flows(sample, "dis")
            scene = float(keyframe_scale(flows, sample["K"], sample["rel_poses"], valid))
            source = "triangulated"
        centre = seq.cam_to_world[ref][:3, 3]
        ratios = [float(np.linalg.norm(seq.cam_to_world[v][:3, 3] - centre) / scene) for v in views]
        report.parallax[ref] = (scene, source, ratios)
        if max(ratios) < min_ratio:
            low.append(ref)
    static = [ref for ref, (_, _, ratios) in report.parallax.items() if max(ratios) < ZERO_BASELINE]
    if static:
        report.problems.append(
            f"keyframe(s) {', '.join(map(str, static))}: every view has the keyframe's own camera centre "
            f"(zero baseline: a paused camera, or copied poses), so nothing can be triangulated there")
        low = [ref for ref in low if ref not in static]
    if low:
        report.warnings.append(
            f"keyframe(s) {', '.join(map(str, low))}: the views' largest baseline is below "
            f"{min_ratio:g} of the scene depth, too little parallax for a useful triangulation; "
            f"choose views farther away (--policy baseline, or --offsets, e.g. "
            f"{tuple(4 * o for o in offsets)})")


def _check_pairs(seq, num_pairs: int, offsets, views_of=None) -> list[tuple[int, int]]:
    n = len(seq)
    margin = max(abs(o) for o in offsets)
    if n < 2:
        raise ValueError(f"{seq.root}: a sequence of {n} frame(s) cannot be checked")
    refs = np.linspace(min(margin, n - 1), max(n - 1 - margin, 0), num_pairs).round().astype(int)
    pairs, why = [], None
    for ref in sorted(set(refs.tolist())):
        try:
            views = (views_of(ref) if views_of is not None
                     else select_frames(seq.cam_to_world, ref, "fixed", offsets, len(offsets)))
        except IndexError as err:  # offsets beyond the sequence
            why = why or str(err)
            continue
        if views:
            # The farthest selected view: the most parallax, so the clearest verdict.
            pairs.append((ref, max(views, key=lambda v: abs(v - ref))))
    if not pairs:
        raise ValueError(f"{seq.root}: no keyframe of a sequence of {n} frames has views with offsets "
                         f"{tuple(offsets)} to check{f' ({why})' if why else ''}; choose other --offsets")
    return pairs


def _check_depth_scale(report: CheckReport, seq, pairs, prepared, K, poses) -> None:
    """A problem when the depth times 10 or 0.1 (DEPTH_FACTORS) fits the poses clearly better
    than the depth as read, on most pairs: a scene in centimetres read as millimetres looks like a
    plausible 0.36 m tabletop on its own, but its points no longer land where the poses put them.
    `poses`: the best-fitting pose hypothesis (wrong poses make every depth scale fit badly, and
    one of them by chance less badly)."""
    rows = {}
    for factor in (1.0, *DEPTH_FACTORS):
        rows[factor] = []
        for ref, view in pairs:
            rel = np.linalg.inv(poses[view]) @ poses[ref]
            (im_k, _, d_k), (im_v, _, d_v) = prepared[ref], prepared[view]
            rows[factor].append({"photometric": photometric(im_k, im_v, factor * d_k, K, rel),
                                 "geometric": geometric(factor * d_k, factor * d_v, K, rel)})
    for factor in DEPTH_FACTORS:
        better = sum(_clearly_lower(mine["geometric"], theirs["geometric"])
                     or (_clearly_lower(mine["photometric"], theirs["photometric"])
                         and not _clearly_lower(theirs["geometric"], mine["geometric"]))
                     for mine, theirs in zip(rows[factor], rows[1.0]))
        if better > len(pairs) / 2:
            report.problems.append(
                f"the depth fits the poses better {factor:g}x {'larger' if factor > 1 else 'smaller'} "
                f"(on {better} of {len(pairs)} pairs): its unit is wrong; pass --depth-scale "
                f"{seq.depth_scale / factor:g} (values per metre; now {seq.depth_scale:g})")
            return


def check_sequence(seq, num_pairs: int = 6, offsets=(-2, -1, 1, 2), size=(240, 320),
                   pairs=None, views_of=None, min_ratio: float = MIN_BASELINE_RATIO) -> CheckReport:
    """Reproject `num_pairs` keyframe pairs under every pose hypothesis; check K and depth scale;
    report the views' parallax. `views_of(ref)` -> the views a command would use (default: the
    fixed `offsets`); `min_ratio`: the parallax warning's threshold (baseline / scene depth).

    Returns the report; `report.problems` is empty when the poses as given fit best, K fits the
    images and the depth has a plausible scale."""
    if views_of is None:
        def views_of(ref):
            return select_frames(seq.cam_to_world, ref, "fixed", tuple(offsets), len(offsets))
    pairs = pairs or _check_pairs(seq, num_pairs, tuple(offsets), views_of)
    first = seq[pairs[0][0]]
    image_size = first.image.shape[:2]
    report = CheckReport(str(seq.root), image_size, first.K, pairs,
                         "photometric / geometric" if seq.has_depth else "epipolar")
    report.problems += check_intrinsics_fit(first.K, image_size)
    prepared, depths = {}, []
    for i in sorted({i for p in pairs for i in p}):
        prepared[i] = prepare_frame(seq[i], size)
        if prepared[i][2] is not None and (prepared[i][2] > 0).any():
            depths.append(np.median(prepared[i][2][prepared[i][2] > 0]))
    K = prepared[pairs[0][0]][1]
    if depths:
        report.median_depth = float(np.median(depths))
        lo, hi = DEPTH_MEDIAN_RANGE
        if not lo <= report.median_depth <= hi:
            report.problems.append(
                f"the median GT depth is {report.median_depth:.3g} m, outside a plausible "
                f"{lo}-{hi} m (the pipeline's range): wrong --depth-scale (values per metre; now "
                f"{seq.depth_scale:g})?")
    for name, hypothesis in HYPOTHESES.items():
        poses = hypothesis(seq.cam_to_world)
        rows = []
        for ref, view in pairs:
            rel = np.linalg.inv(poses[view]) @ poses[ref]
            (im_k, _, d_k), (im_v, _, d_v) = prepared[ref], prepared[view]
            if seq.has_depth:
                rows.append({"photometric": photometric(im_k, im_v, d_k, K, rel),
                             "geometric": geometric(d_k, d_v, K, rel)})
            else:
                rows.append({"epipolar": epipolar(im_k, im_v, K, rel)})
        report.errors[name] = rows
    given = report.errors["as given"]
    key = "geometric" if seq.has_depth else "epipolar"
    # With depth, a pair prefers an alternative whose geometric error is clearly lower, or whose
    # photometric error is clearly lower while the geometric one cannot tell them apart: at a
    # short baseline a wrong pose moves the reprojected depth less than the sensor's noise (3 %
    # depth noise at 5 mm per frame: 0.029 either way, photometric 1.0 against 11.0).
    measures = ("geometric", "photometric") if seq.has_depth else ("epipolar",)
    better_fits = {}
    for name in ("inverted", "transposed R"):
        better, ratios = 0, []
        for mine, theirs in zip(report.errors[name], given):
            fits = {m: _clearly_lower(mine[m], theirs[m]) for m in measures}
            ambiguous = seq.has_depth and not _clearly_lower(theirs["geometric"], mine["geometric"])
            if fits[measures[0]] or (ambiguous and fits["photometric"]):
                better += 1
            ratios.append(mine[measures[-1]] / max(theirs[measures[-1]], 1e-12))
        if better > len(pairs) / 2:
            better_fits[name] = (better, np.nanmedian(ratios))
    best = "as given"
    if better_fits:  # report the best-fitting alternative only: most pairs, then the lowest error
        best = min(better_fits, key=lambda n: (-better_fits[n][0], better_fits[n][1]))
        report.problems.append(
            f"{ADVICE[best]} (it fits better on {better_fits[best][0]} of {len(pairs)} pairs)")
    if seq.has_depth:
        _check_depth_scale(report, seq, pairs, prepared, K, HYPOTHESES[best](seq.cam_to_world))
    runs = repeated_poses(seq.cam_to_world, seq.names)
    if runs:
        report.warnings.append(f"{len(runs)} run(s) of frames share one pose: {', '.join(runs[:5])}"
                               f"{' ...' if len(runs) > 5 else ''}; views among them have no parallax")
    _check_parallax(report, seq, sorted({ref for ref, _ in pairs}), views_of, tuple(offsets), size, prepared,
                    min_ratio)
    poor = [row[key] for row in given if not row[key] <= POOR_FIT[key]]  # (nan and inf count as poor)
    if len(poor) > len(pairs) / 2:
        report.problems.append(
            f"the poses as given do not explain the images: median {key} error above "
            f"{POOR_FIT[key]} on {len(poor)} of {len(pairs)} pairs (wrong frames' poses, units or "
            f"intrinsics?)")
    return report
