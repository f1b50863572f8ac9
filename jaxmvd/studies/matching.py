"""Front ends that use the known poses, tried against DIS flow (experiments/matching_study.py,
docs/results/matching.md). Each returns flows [V, H, W, 2] and validity [V, H, W] as the flow
sources of `jaxmvd.pipeline.flow` do, so the same triangulation and DRN sit on top:

- `dis`, `dis_rot` (the views warped by the known rotation first): `jaxmvd.pipeline.flow`;
- `dis_fine`: DIS with a finer last level and more refinement (patch 8, stride 3, 25 gradient
  steps, 5 variational iterations; the preset is patch 8, stride 4, finest scale 1, 16 and 5);
- `sgm`: a plane sweep along the epipolar lines (inverse depth, census 7x7 Hamming cost, summed
  over the views), semi-global aggregation on 4 paths (Hirschmueller 2008), winner-take-all with
  a parabolic sub-plane fit; the depth is then turned into flows by the poses;
- `sweepnet`: a plane-sweep network learnt here from exact correspondences (GT depth of training
  scenes only): shared features at 1/4 resolution, their correlation over 48 inverse-depth planes
  spanning 0.2-5x the keyframe's DIS scale (scale-free), a small 2-D U-Net over the cost, soft
  argmin; depth turned into flows by the poses.

A front end that outputs depth gives flows that agree with the poses exactly: its triangulation
reproduces its depth, with a residual of 0 (one view) or the views' disagreement (several), and
the sqrt Hessian of the parallax as for any flow.
"""

from __future__ import annotations

import cv2
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxmvd.geometry import flow_from_depth, keyframe_scale
from jaxmvd.pipeline.flow import FLOW_SOURCES

FINE_DIS = dict(patch=8, stride=3, finest=0, gradient=25, variational=5)


def dis_fine_flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    gray = [cv2.cvtColor(np.clip(im, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY) for im in (a, b)]
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis.setPatchSize(FINE_DIS["patch"])
    dis.setPatchStride(FINE_DIS["stride"])
    dis.setFinestScale(FINE_DIS["finest"])
    dis.setGradientDescentIterations(FINE_DIS["gradient"])
    dis.setVariationalRefinementIterations(FINE_DIS["variational"])
    return dis.calc(gray[0], gray[1], None).astype(np.float32)


def depth_to_flows(depth: np.ndarray, K, rel_poses) -> tuple[np.ndarray, np.ndarray]:
    """Flows [V, H, W, 2] and validity (depth > 0, in front of the view) of a keyframe depth."""
    out = [flow_from_depth(jnp.asarray(depth), jnp.asarray(K), jnp.asarray(pose), return_valid=True)
           for pose in rel_poses]
    flows = np.stack([np.asarray(f) for f, _ in out])
    valid = np.stack([np.asarray(v) for _, v in out]) & (depth > 0)[None]
    return flows, valid


# --- SGM plane sweep --------------------------------------------------------------------------

SGM = dict(planes=64, radius=3, p1=0.1, p2=3.0, near=0.2, far=5.0)  # penalties per census bit


def _census(gray: np.ndarray, r: int) -> np.ndarray:
    h, w = gray.shape
    padded = np.pad(gray, r, mode="edge")
    return np.stack([padded[r + dy:r + dy + h, r + dx:r + dx + w] < gray
                     for dy in range(-r, r + 1) for dx in range(-r, r + 1) if dy or dx], -1)


def _path(cost: np.ndarray, p1: float, p2: float) -> np.ndarray:
    """SGM's aggregation along axis 1 of cost [H, W, D] (left to right)."""
    out = np.empty_like(cost)
    out[:, 0] = cost[:, 0]
    for x in range(1, cost.shape[1]):
        prev = out[:, x - 1]
        low = prev.min(-1, keepdims=True)
        shifted = np.minimum(np.pad(prev[:, 1:], ((0, 0), (0, 1)), constant_values=np.inf),
                             np.pad(prev[:, :-1], ((0, 0), (1, 0)), constant_values=np.inf)) + p1
        out[:, x] = cost[:, x] + np.minimum(np.minimum(prev, shifted), low + p2) - low
    return out


def sgm_depth(images: np.ndarray, K, rel_poses, scale: float, s: dict = SGM) -> np.ndarray:
    """Depth [H, W] of the keyframe (images[0]) by the census plane sweep over its views and SGM;
    the planes span (near, far) x `scale` in inverse depth (scale-free)."""
    gray = [cv2.cvtColor(np.clip(im, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY) for im in images]
    h, w = gray[0].shape
    ref = _census(gray[0], s["radius"])
    bits = ref.shape[-1]
    inverse = np.linspace(1 / (s["far"] * scale), 1 / (s["near"] * scale), s["planes"])
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(np.asarray(K, np.float64)).T
    cost = np.zeros((h, w, s["planes"]), np.float32)
    seen = np.zeros((h, w, s["planes"]), np.float32)
    for image, pose in zip(gray[1:], np.asarray(rel_poses, np.float64)):
        census = _census(image, s["radius"])
        for i, q in enumerate(inverse):
            x = (rays / q @ pose[:3, :3].T + pose[:3, 3]) @ np.asarray(K, np.float64).T
            front = x[..., 2] > 1e-9
            z = np.where(front, x[..., 2], 1.0)
            col, row = np.round(x[..., 0] / z).astype(np.int64), np.round(x[..., 1] / z).astype(np.int64)
            inside = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
            hamming = (census[np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)] != ref).sum(-1)
            cost[..., i] += np.where(inside, hamming, 0)
            seen[..., i] += inside
    cost = np.where(seen > 0, cost / np.maximum(seen, 1), bits / 2.0).astype(np.float32)
    p1, p2 = s["p1"] * bits, s["p2"] * bits
    total = _path(cost, p1, p2) + _path(cost[:, ::-1], p1, p2)[:, ::-1]
    transposed = np.ascontiguousarray(cost.transpose(1, 0, 2))
    total += (_path(transposed, p1, p2) + _path(transposed[:, ::-1], p1, p2)[:, ::-1]).transpose(1, 0, 2)
    best = np.clip(total.argmin(-1), 1, s["planes"] - 2)
    c = [np.take_along_axis(total, (best + d)[..., None], -1)[..., 0] for d in (-1, 0, 1)]
    curvature = c[0] - 2 * c[1] + c[2]
    offset = np.where(curvature > 0, 0.5 * (c[0] - c[2]) / np.maximum(curvature, 1e-6), 0.0)
    q = inverse[0] + (best + np.clip(offset, -0.5, 0.5)) * (inverse[1] - inverse[0])
    return np.where(seen.max(-1) > 0, 1.0 / q, 0.0).astype(np.float32)


# --- the learned plane sweep --------------------------------------------------------------------

PLANES, STRIDE, SPAN = 48, 4, (0.2, 5.0)


class _Conv(nn.Module):
    features: int
    stride: int = 1
    kernel: int = 3

    @nn.compact
    def __call__(self, x):
        x = nn.Conv(self.features, (self.kernel,) * 2, (self.stride,) * 2, padding=self.kernel // 2)(x)
        return nn.relu(nn.GroupNorm(num_groups=8)(x))


class SweepNet(nn.Module):
    """images [V+1, H, W, 3] in [0, 1], K [3, 3], rel_poses [V, 4, 4], scale (the keyframe's DIS
    scale) -> depth [H, W] (planes in units of the scale: scale-free)."""

    @nn.compact
    def __call__(self, images, K, rel_poses, scale):
        x = _Conv(16, 2, 5)(images)
        x = _Conv(32, 2)(x)
        x = x + _Conv(32)(_Conv(32)(x))
        feats = nn.Conv(32, (1, 1))(x)
        k = K.at[:2].divide(STRIDE)
        inverse = jnp.linspace(1 / (SPAN[1] * scale), 1 / (SPAN[0] * scale), PLANES)
        h, w = feats.shape[1:3]
        v, u = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
        rays = jnp.stack([u, v, jnp.ones_like(u)], -1) @ jnp.linalg.inv(k).T
        total, count = 0.0, 0.0
        for view in range(rel_poses.shape[0]):
            def plane(q, pose=rel_poses[view], f=feats[view + 1]):
                x = (rays / q @ pose[:3, :3].T + pose[None, None, :3, 3]) @ k.T
                z = jnp.maximum(x[..., 2], 1e-6)
                px, py = x[..., 0] / z, x[..., 1] / z
                inside = (x[..., 2] > 1e-6) & (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
                x0 = jnp.clip(jnp.floor(px), 0, w - 2).astype(jnp.int32)
                y0 = jnp.clip(jnp.floor(py), 0, h - 2).astype(jnp.int32)
                ax, ay = jnp.clip(px - x0, 0, 1)[..., None], jnp.clip(py - y0, 0, 1)[..., None]
                top = f[y0, x0] * (1 - ax) + f[y0, x0 + 1] * ax
                bottom = f[y0 + 1, x0] * (1 - ax) + f[y0 + 1, x0 + 1] * ax
                return jnp.mean(feats[0] * (top * (1 - ay) + bottom * ay), -1), inside
            corr, inside = jax.vmap(plane)(inverse)
            total, count = total + jnp.where(inside, corr, 0.0), count + inside
        cost = jnp.where(count > 0, total / jnp.maximum(count, 1), 0.0)
        y = jnp.concatenate([jnp.moveaxis(cost, 0, -1), feats[0]], -1)[None]
        a = _Conv(64)(y)
        b = _Conv(96, 2)(a)
        c = _Conv(128)(_Conv(128, 2)(b))
        b = _Conv(96)(jnp.concatenate([jax.image.resize(c, b.shape[:-1] + (128,), "bilinear"), b], -1))
        a = _Conv(64)(jnp.concatenate([jax.image.resize(b, a.shape[:-1] + (96,), "bilinear"), a], -1))
        logits = nn.Conv(PLANES, (3, 3), padding=1)(a)[0]
        q = jnp.sum(jax.nn.softmax(logits, -1) * inverse[None, None], -1)
        return 1.0 / jax.image.resize(q, images.shape[1:3], "bilinear")


def sweepnet_example(sample: dict) -> dict:
    """The network's inputs of a sample (`build_sample`), with the keyframe's scale from DIS."""
    flows, valid = FLOW_SOURCES["dis"](sample, None)
    scale = float(keyframe_scale(flows, sample["K"], sample["rel_poses"], valid))
    return {"images": (sample["images"] / 255.0).astype(np.float32), "K": sample["K"].astype(np.float32),
            "rel_poses": sample["rel_poses"].astype(np.float32), "scale": np.float32(scale),
            "gt": sample["gt_depth"].astype(np.float32)}


def train_sweepnet(examples: list[dict], steps: int, seed: int = 0, batch: int = 4, lr: float = 1e-3,
                   log=print):
    """Variables of a SweepNet trained on `examples` (`sweepnet_example`, one view each) with the
    L1 of log depth against GT, Adam with cosine decay; batches drawn at random with `seed`."""
    import optax

    model = SweepNet()
    first = jax.tree.map(jnp.asarray, {k: v for k, v in examples[0].items() if k != "gt"})
    params = model.init(jax.random.key(seed), first["images"], first["K"], first["rel_poses"], first["scale"])
    optimizer = optax.adam(optax.cosine_decay_schedule(lr, steps))
    state = optimizer.init(params)

    def loss(p, e):
        depth = model.apply(p, e["images"], e["K"], e["rel_poses"], e["scale"])
        valid = e["gt"] > 0
        error = jnp.abs(jnp.log(depth) - jnp.log(jnp.where(valid, e["gt"], 1.0)))
        return jnp.sum(jnp.where(valid, error, 0.0)) / jnp.maximum(valid.sum(), 1)

    @jax.jit
    def step(p, s, b):
        value, grads = jax.value_and_grad(lambda q: jnp.mean(jax.vmap(lambda e: loss(q, e))(b)))(p)
        updates, s = optimizer.update(grads, s, p)
        return optax.apply_updates(p, updates), s, value

    rng = np.random.default_rng(seed)
    for i in range(steps):
        chosen = [examples[j] for j in rng.choice(len(examples), batch, replace=len(examples) < batch)]
        stacked = {k: jnp.asarray(np.stack([e[k] for e in chosen])) for k in chosen[0]}
        params, state, value = step(params, state, stacked)
        if i % 100 == 0 or i == steps - 1:
            log(f"sweepnet step {i}: loss {float(value):.4f}")
    return params


def sweepnet_source(params):
    """A flow source of a trained SweepNet (one jitted program per view count)."""
    model = SweepNet()
    run = jax.jit(lambda p, e: model.apply(p, e["images"], e["K"], e["rel_poses"], e["scale"]))

    def source(sample, raft=None):
        e = sweepnet_example(sample)
        depth = np.asarray(run(params, {k: jnp.asarray(v) for k, v in e.items() if k != "gt"}))
        return depth_to_flows(depth, sample["K"], sample["rel_poses"])

    return source


def sgm_source(sample, raft=None):
    flows, valid = FLOW_SOURCES["dis"](sample, None)
    scale = float(keyframe_scale(flows, sample["K"], sample["rel_poses"], valid))
    depth = sgm_depth(sample["images"], sample["K"], sample["rel_poses"], scale)
    return depth_to_flows(depth, sample["K"], sample["rel_poses"])


def dis_fine_source(sample, raft=None):
    images = sample["images"]
    flows = np.stack([dis_fine_flow(images[0], im) for im in images[1:]])
    return flows, np.ones(flows.shape[:-1], bool)
