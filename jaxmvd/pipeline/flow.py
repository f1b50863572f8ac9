"""Flow sources: keyframe -> view flows [V, H, W, 2] in pixels and a validity mask [V, H, W].

| name        | flow                                                  | valid                            |
| ----------- | ----------------------------------------------------- | -------------------------------- |
| `gt`        | induced by the keyframe's GT depth and the GT poses   | GT depth > 0, in front of the view |
| `dis`       | OpenCV DIS optical flow (medium preset)               | everywhere                       |
| `raft`      | RAFT (`RaftFlow`: a model, its variables, iterations) | everywhere                       |
| `raft_flip` | RAFT with flip test-time augmentation (REFERENCE §2.2) | everywhere                      |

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


FLOW_SOURCES: dict[str, Callable] = {"gt": _gt, "dis": _dis, "raft": _raft(False), "raft_flip": _raft(True)}


def compute_flows(sample: dict, source: str, raft: RaftFlow | None = None):
    """(flows [V, H, W, 2] float32, valid [V, H, W] bool) of a sample (`build_sample`)."""
    if source not in FLOW_SOURCES:
        raise ValueError(f"unknown flow source {source!r}; use one of {sorted(FLOW_SOURCES)}")
    return FLOW_SOURCES[source](sample, raft)
