"""Train the small RGB -> normal network on normals of GT depth and compare normal sources.

    python experiments/train_normals.py                 # the embedded HoloLens sample
    python experiments/train_normals.py --shared        # + HoloLens, 7-Scenes, ScanNet in ../shared/data

Each sequence's last 25 % of frames are held out (contiguous, so that no near-duplicate of a
test frame is trained on). On the held-out frames it prints the angular error against normals
of GT depth for: the learned network, normals of the DIS-triangulated depth (the "depth"
source without GT), and a constant fronto-parallel normal. Writes the weights (orbax), the
table and a figure to --out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxmvd.data.catalog import open_named, shared_data_dir
from jaxmvd.data.sample import prepare_frame
from jaxmvd.geometry import normals_from_depth, select_frames
from jaxmvd.pipeline import triangulate_sample
from jaxmvd.pipeline.keyframe import keyframe_samples
from jaxmvd.train.normals import evaluate_normals, normal_targets, train_normal_net


def load(name: str, size, stride: int):
    seq, offsets = open_named(name)
    split = int(0.75 * len(seq))
    train, test = [], []
    for i in range(0, len(seq), stride):
        image, K, depth = prepare_frame(seq[i], size)
        item = (image / 255.0, normal_targets(depth, K), i)
        (train if i < split else test).append(item)
    return seq, offsets, train, test


def triangulated_normals(seq, ref: int, offsets, size):
    pairs = [(ref, select_frames(seq.cam_to_world, ref, "fixed", offsets))]
    ((sample, flows, valid),) = keyframe_samples(seq, pairs, size, "dis", progress=False)
    tri = triangulate_sample(sample, flows, valid)
    return np.asarray(normals_from_depth(tri.depth, jnp.asarray(sample["K"])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shared", action="store_true")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    parser.add_argument("--stride", type=int, default=1, help="use every n-th frame")
    parser.add_argument("--out", type=Path, default=Path("outputs/normals"))
    args = parser.parse_args()
    size = tuple(args.size)

    names = ["hololens_dvmvs", "7scenes_redkitchen", "scannet_scene0707_00"] if args.shared else ["embedded"]
    data = {name: load(name, size, args.stride) for name in names
            if name == "embedded" or (shared_data_dir() / name).is_dir()}
    images = np.stack([x[0] for d in data.values() for x in d[2]]).astype(np.float32)
    targets = np.stack([x[1] for d in data.values() for x in d[2]])
    print(f"training on {len(images)} frames of {', '.join(data)} at {size[0]}x{size[1]}, {args.steps} steps")
    model, variables, losses = train_normal_net(images, targets, steps=args.steps, batch_size=args.batch)
    print(f"loss (1 - cos): first 20 steps {np.mean(losses[:20]):.3f}, last 20 {np.mean(losses[-20:]):.3f}")

    lines = ["| sequence | source | mean° | median° | <11.25° % | <22.5° % | <30° % |", "|---" * 7 + "|"]
    example = None
    for name, (seq, offsets, _, test) in data.items():
        net = [np.asarray(model.apply(variables, jnp.asarray(x[0][None], jnp.float32)))[0] for x in test]
        tri = [triangulated_normals(seq, x[2], offsets, size) for x in test]
        const = np.broadcast_to(np.array([0, 0, -1.0], np.float32), (len(test), *size, 3))
        preds = {"network": np.stack(net), "depth (DIS triangulation)": np.stack(tri),
                 "constant (0, 0, -1)": const}
        target = np.stack([x[1] for x in test])
        for source, pred in preds.items():
            # The DIS-triangulated normals are undefined at holes: scored where defined, and
            # their coverage is part of the row.
            defined = np.sum(np.abs(pred), axis=-1) > 0
            m = evaluate_normals(pred, np.where(defined[..., None], target, 0))
            cover = 100 * defined[np.sum(np.abs(target), -1) > 0].mean()
            label = source if cover > 99.9 else f"{source}, {cover:.0f} % defined"
            lines.append(f"| {name} ({len(test)} held-out) | {label} | {m['mean']:.1f} | {m['median']:.1f} | "
                         f"{m['<11.25']:.1f} | {m['<22.5']:.1f} | {m['<30.0']:.1f} |")
        example = example or (test[0][0], target[0], net[0], tri[0])
    table = "\n".join(lines)
    print(table)

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(table + "\n")
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save((args.out / "normal_net").resolve(), variables, force=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    titles = ("image", "GT-depth normals", "learned network", "DIS-triangulated depth")
    for ax, im, title in zip(axes, example, titles):
        ax.imshow(im if title == "image" else np.clip(0.5 - 0.5 * im, 0, 1))
        ax.set_title(title)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(args.out / "normals.png", dpi=80)
    print(f"wrote {args.out}/table.md, normals.png and the weights in {args.out}/normal_net")


if __name__ == "__main__":
    main()
