"""Could the baseline policy choose its own ratio without GT? GT-free statistics of the
triangulation (DIS flow, the scale-free gate) at several ratios, beside its GT RMSE, on the
keyframes and sequences of `views_study.py`.

    python experiments/views_criteria.py --out docs/results/views_criteria.json

Per ratio, means over keyframes of: rmse (GT; scores only), gt_medrel (GT median |d - gt| / gt),
share (pixels triangulated), med_rel / p90_rel (median / 90th percentile of the gate's test,
residual / (sqrt_hessian * depth)), good / good1 (share of pixels whose test is <= 0.2 / 0.1),
fb_ok (share of pixels whose DIS flow to a view and back lands within FB_PIXELS of where it
started, `jaxmvd.pipeline.views.forward_backward_ok`, mean over views: the flow's gross
failures, which the gate's first-order test does not see), good_fb (share with test <= 0.2
and the flow consistent in every view: what `choose_ratio` maximises).
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from views_study import SIZE, rmse_on_gt, study_cases, triangulated  # noqa: E402

from jaxmvd.geometry import select_frames  # noqa: E402
from jaxmvd.pipeline.views import CANDIDATE_RATIOS as RATIOS  # noqa: E402
from jaxmvd.pipeline.views import USABLE_TEST, forward_backward_ok, scene_depth  # noqa: E402


def stats(seq, refs, depth, ratio) -> dict:
    """Means over keyframes `refs` of the module's statistics at one ratio."""
    rows = []
    for ref in refs:
        views = select_frames(seq.cam_to_world, ref, "baseline", scene_depth=depth, ratio=ratio)
        sample, tri = triangulated(seq, ref, views)
        d, res, sh = (np.asarray(x) for x in (tri.depth, tri.residual, tri.sqrt_hessian))
        has = (d > 0) & (sh > 0)
        rel = np.where(has, res / np.where(has, sh * d, 1), np.nan)
        gt = sample["gt_depth"]
        rmse = rmse_on_gt(d, gt)
        scored = (gt > 0) & (d > 0)
        absrel = np.nanmedian(np.where(scored, np.abs(d - gt) / np.where(scored, gt, 1), np.nan))
        images = sample["images"]
        fb = np.stack([forward_backward_ok(images[0], view) for view in images[1:]])
        good = np.where(has, rel, np.inf) <= USABLE_TEST
        rows.append(dict(rmse=rmse, share=float(has.mean()), med_rel=float(np.nanmedian(rel)),
                         p90_rel=float(np.nanpercentile(rel, 90)),
                         good=float(good.mean()), fb_ok=float(fb.mean()),
                         good_fb=float(np.mean(good & fb.all(0))),
                         good1=float(np.mean(np.where(has, rel, np.inf) <= 0.1)),
                         gt_medrel=float(absrel)))
    return {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/views_criteria.json"))
    args = p.parse_args(argv)
    # (the JSON's keys, as first written)
    keys = {"hololens": "hololens", "redkitchen": "redkitchen", "redkitchen_every4": "redkitchen4",
            "synthetic_dense": "dense"}
    out = {}
    for (_, short), (seq, refs) in study_cases().items():
        name = keys[short]
        t, depth = time.time(), scene_depth(seq, SIZE)
        out[name] = {str(r): stats(seq, refs, depth, r) for r in RATIOS}
        for r, v in out[name].items():
            print(name, r, " ".join(f"{k}={x:.4f}" for k, x in v.items()), flush=True)
        print(name, "s", time.time() - t, flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
