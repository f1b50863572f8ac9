"""How much of the oracle's gain could other uncertainty rankings earn? A diagnostic.

    python experiments/diagnose_uncertainty.py --checkpoint runs/shared_global_sigma \
        hololens_dvmvs:150:200 7scenes_redkitchen:400:500

For each frame range (keyframes and views inside it, fixed offsets, the checkpoint's flow and
normal source, built as training builds them) it runs the trained DRN on every keyframe and on
its mirror image, pools the scored pixels (GT and a triangulated depth, as `evaluate.py`) and
prints each ranking's share of the oracle's RMSE gain at 90 % kept, 1 - rmse_kept(90) /
rmse_kept(100) over the oracle's:

- predicted sigma (what `evaluate.py` reports), and sigma averaged over the flip pair;
- flip disagreement |d - mirror(d(mirror x))|, and sqrt(sigma^2 + disagreement^2);
- the change over the IRM steps, abs(d_K - d_0);
- the keyframe oracle: every pixel ranked by its keyframe's true RMSE (knows which keyframes
  are bad, nothing within one), and that RMSE times sigma over its keyframe's median sigma.
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from jaxmvd.pipeline.keyframe import DEPTH_RANGE
from jaxmvd.train.data import DRN_KEYS, FrameRange, flip_horizontally, triangulated_keyframes
from jaxmvd.train.experiment import load_trained
from jaxmvd.train.normals import load_normal_network
from jaxmvd.train.settings import parse_ranges


def gain_share(err: np.ndarray, rank: np.ndarray, kept: float = 0.9) -> float:
    """1 - RMSE of the `kept` least-ranked pixels / RMSE of all."""
    e2 = err[np.argsort(rank, kind="stable")] ** 2
    return 1.0 - float(np.sqrt(e2[: int(round(kept * len(e2)))].mean() / e2.mean()))


def pooled_pixels(model, variables, meta, raft, r: FrameRange, progress: bool = True) -> dict:
    """Per scored pixel of the range's keyframes: gt, depth, flipped depth, sigma, flipped sigma,
    first-step depth and the keyframe index (all NumPy, pooled). The DRN inputs come from the
    training data path (`triangulated_keyframes`, not cached), with the checkpoint's flow and
    normal source."""
    d = meta["data"]
    x_all = triangulated_keyframes(r, size=tuple(d["size"]), policy="fixed", offsets=(), num_views=4,
                                   flow=d["flow"], normals=d["normals"], raft=raft,
                                   normal_network=load_normal_network(meta), progress=progress)
    relative = meta["optim"]["loss_error"] == "relative"
    apply = jax.jit(lambda v, x: model.apply(v, x["image"], x["normals"], x["tri_depth"], x["confidence"]))

    def outputs(o, step=-1, flip=False):
        dep = np.clip(np.asarray(o["depth"][step, 0, ..., 0]), *DEPTH_RANGE)
        sig = np.exp(np.asarray(o["log_scale"][step, 0, ..., 0]))
        if flip:  # back to the keyframe's orientation
            dep, sig = dep[:, ::-1], sig[:, ::-1]
        return dep, sig * dep if relative else sig  # sigma in metres

    out = {k: [] for k in ("gt", "depth", "depth_flip", "sigma", "sigma_flip", "depth_0", "keyframe")}
    for i in range(len(x_all["image"])):
        x = {k: x_all[k][i:i + 1] for k in DRN_KEYS}
        plain, mirrored = apply(variables, x), apply(variables, flip_horizontally(x, np.array([True])))
        dep, sig = outputs(plain)
        dep_f, sig_f = outputs(mirrored, flip=True)
        gt = x["gt_depth"][0]
        mask = (gt > 0) & (x["tri_depth"][0, ..., 0] > 0)
        values = (gt, dep, dep_f, sig, sig_f, outputs(plain, 0)[0], np.full(mask.shape, i))
        for k, v in zip(out, values):
            out[k].append(v[mask])
    return {k: np.concatenate(v) for k, v in out.items()}


def rankings(p: dict) -> tuple[dict, float]:
    err = np.abs(p["depth"] - p["gt"])
    disagreement = np.abs(p["depth"] - p["depth_flip"])
    sigma_pair = 0.5 * (p["sigma"] + p["sigma_flip"])
    keyframes, index = np.unique(p["keyframe"], return_inverse=True)
    kf_rmse = np.sqrt(np.bincount(index, err ** 2) / np.bincount(index))[index]
    kf_sigma = np.array([np.median(p["sigma"][index == i]) for i in range(len(keyframes))])[index]
    ranks = {
        "predicted sigma": p["sigma"],
        "sigma, flip-pair mean": sigma_pair,
        "flip disagreement": disagreement,
        "sqrt(sigma^2 + disagreement^2)": np.hypot(sigma_pair, disagreement),
        "IRM change, abs(d_K - d_0)": np.abs(p["depth"] - p["depth_0"]),
        "keyframe oracle (keyframe RMSE)": kf_rmse,
        "keyframe oracle x sigma / keyframe median sigma": kf_rmse * p["sigma"] / kf_sigma,
    }
    oracle = gain_share(err, err)
    return {k: gain_share(err, r) / oracle for k, r in ranks.items()}, oracle


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a training WORKDIR")
    ap.add_argument("ranges", nargs="+", help="frame ranges SEQ:START:STOP")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    model, variables, meta, raft = load_trained(args.checkpoint)
    ranges = [r for spec in args.ranges for r in parse_ranges(spec)]
    table = {}
    for r in ranges:
        name = f"{r.sequence}[{r.start}:{r.stop}]"
        table[name], oracle = rankings(pooled_pixels(model, variables, meta, raft, r, not args.no_progress))
        print(f"{name}: the oracle gains {100 * oracle:.1f} % of the RMSE at 90 % kept")
    names = list(next(iter(table.values())))
    print("\n| ranking | " + " | ".join(table) + " |\n|---|" + "---|" * len(table))
    for n in names:
        print(f"| {n} | " + " | ".join(f"{100 * t[n]:.1f} %" for t in table.values()) + " |")


if __name__ == "__main__":
    main()
