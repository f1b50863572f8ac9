"""Flow sources: keyframe -> view flows [V, H, W, 2] in pixels and a validity mask [V, H, W].

| name        | flow                                                  | valid                            |
| ----------- | ----------------------------------------------------- | -------------------------------- |
| `gt`        | induced by the keyframe's GT depth and the GT poses   | GT depth > 0, in front of the view |
| `dis`       | OpenCV DIS optical flow (medium preset)               | everywhere                       |
| `raft`      | RAFT (`RaftFlow`: a model, its variables, iterations) | everywhere                       |
| `raft_flip` | RAFT with flip test-time augmentation (REFERENCE §2.2) | everywhere                      |
| `dis_rot`   | DIS on views warped by the known rotation (K R K^-1), composed | inside the warped view |

The mask says where a flow is a match at all; `jaxmvd.geometry.triangulate(..., flow_valid=)`
leaves the other views of a pixel out. (GT-induced flow is 0 where the point lies behind a
view: triangulating that zero as a match made the `gt` upper bound inexact at wide baselines.)
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxmvd.geometry import flow_from_depth
from jaxmvd.models.raft import RAFT, flip_tta_flow


@jax.jit
def gt_flows(gt_depth, K, rel_poses):
    """Flows [V, H, W, 2] and validity [V, H, W] induced by GT depth [H, W] for each view pose."""
    return jax.vmap(lambda pose: flow_from_depth(gt_depth, K, pose, return_valid=True))(rel_poses)


def dis_flow(image_ref: np.ndarray, image_view: np.ndarray) -> np.ndarray:
    """OpenCV DIS flow (medium preset) from the keyframe to a view, float32 [H, W, 2] pixels."""
    gray = [cv2.cvtColor(np.clip(im, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
            for im in (image_ref, image_view)]
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    return dis.calc(gray[0], gray[1], None).astype(np.float32)


@dataclass(frozen=True)
class RaftFlow:
    """A RAFT network ready to run: all V views of a keyframe go through it as one batch, the
    keyframe's feature and context encodings computed once (`RAFT`'s one-to-many mode)."""

    model: RAFT
    variables: Any
    iters: int = 12
    _apply: dict = field(default_factory=dict, compare=False, repr=False)

    def __call__(self, images: np.ndarray, flip: bool = False) -> np.ndarray:
        """images [V+1, H, W, 3] in [0, 255], keyframe first -> flows [V, H, W, 2]."""
        if flip not in self._apply:
            self._apply[flip] = jax.jit(functools.partial(self.flows, flip=flip))
        images = jnp.asarray(images, jnp.float32)
        return np.asarray(self._apply[flip](self.variables, images))

    def flows(self, variables, images, flip: bool = False):
        """Traceable: images [V+1, H, W, 3] (keyframe first) -> flows [V, H, W, 2]."""
        ref, views = images[:1], images[1:]
        if flip:
            return flip_tta_flow(self.model, variables, ref, views, self.iters)
        return self.model.apply(variables, ref, views, iters=self.iters)


def _gt(sample, raft):
    flows, valid = gt_flows(sample["gt_depth"], sample["K"], sample["rel_poses"])
    return np.asarray(flows), np.asarray(valid)


def _everywhere(flows):
    return flows, np.ones(flows.shape[:-1], bool)


def _dis(sample, raft):
    images = sample["images"]
    return _everywhere(np.stack([dis_flow(images[0], im) for im in images[1:]]))


def _raft(flip: bool):
    def source(sample, raft: RaftFlow | None):
        if raft is None:
            raise ValueError("flow source 'raft' needs a RAFT network (raft=RaftFlow(model, variables))")
        return _everywhere(raft(sample["images"], flip=flip))

    return source


def infinite_homography(K: np.ndarray, rel_pose: np.ndarray) -> np.ndarray:
    """H = K R K^-1 of T_{view<-key} = [R | t]: where a keyframe pixel's point at infinity lands in
    the view (homogeneous pixels). Warping the view by it removes the rotation's flow exactly,
    leaving only the translation's parallax, along lines through the epipole."""
    K = np.asarray(K, np.float64)
    return K @ np.asarray(rel_pose, np.float64)[:3, :3] @ np.linalg.inv(K)


def _apply_homography(H: np.ndarray, u: np.ndarray, v: np.ndarray):
    x = H[0, 0] * u + H[0, 1] * v + H[0, 2]
    y = H[1, 0] * u + H[1, 1] * v + H[1, 2]
    w = H[2, 0] * u + H[2, 1] * v + H[2, 2]
    # Guard: a point at infinity of the view (w ~ 0, a 90 degree turn) has no pixel; it is left
    # out of `valid` by the caller.
    ok = np.abs(w) > 1e-9
    w = np.where(ok, w, 1.0)
    return x / w, y / w, ok & (w > 0)


def rotation_compensated(source: Callable) -> Callable:
    """The flow source `source` run on views first warped by their infinite homography (the
    known rotation undone: `infinite_homography`), its flows composed back through it: keyframe
    pixel p matches H (p + f'(p)) in the view. The matcher then sees only the translation's
    parallax; under pure rotation the result is exact whatever the matcher (f' = 0). Pixels whose
    match leaves the warped view's image are not valid."""

    def compensated(sample, raft):
        images, K = sample["images"], np.asarray(sample["K"], np.float64)
        height, width = images.shape[1:3]
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        homographies = [infinite_homography(K, pose) for pose in sample["rel_poses"]]
        warped = [cv2.warpPerspective(np.asarray(view, np.float32), H, (width, height),
                                      flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_REPLICATE)
                  for view, H in zip(images[1:], homographies)]
        flows, valid = source({**sample, "images": np.stack([images[0], *warped])}, raft)
        out, ok = [], []
        for f, good, H in zip(flows, valid, homographies):
            su, sv = u + f[..., 0], v + f[..., 1]  # the match in the warped view
            x, y, front = _apply_homography(H, su, sv)
            inside = (su >= 0) & (su <= width - 1) & (sv >= 0) & (sv <= height - 1)
            out.append(np.stack([x - u, y - v], -1).astype(np.float32))
            ok.append(good & front & inside)
        return np.stack(out), np.stack(ok)

    return compensated


FLOW_SOURCES: dict[str, Callable] = {"gt": _gt, "dis": _dis, "raft": _raft(False), "raft_flip": _raft(True),
                                     "dis_rot": rotation_compensated(_dis)}


def compute_flows(sample: dict, source: str, raft: RaftFlow | None = None):
    """(flows [V, H, W, 2] float32, valid [V, H, W] bool) of a sample (`build_sample`)."""
    if source not in FLOW_SOURCES:
        raise ValueError(f"unknown flow source {source!r}; use one of {sorted(FLOW_SOURCES)}")
    return FLOW_SOURCES[source](sample, raft)
