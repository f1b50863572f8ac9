"""Normal sources for the DRN's normal encoder, chosen per run (jit-able, batched).

- `tri_depth`: normals of the triangulated depth (what a deployed system has);
- `gt_depth`: normals of GT depth (an oracle, for the ablation's upper bound only);
- `constant`: a fronto-parallel (0, 0, -1) everywhere (the encoder then sees no normals);
- `network`: the small learned RGB -> normal net (`jaxmvd.models.normal_net`), trained by the
  `normals` stage.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxmvd.geometry import normals_from_depth

NORMAL_SOURCES = ("tri_depth", "gt_depth", "constant", "network")


def keyframe_normals(source: str, image, tri_depth, K, gt_depth=None, network=None):
    """Unit normals [B, H, W, 3] (0 where undefined) of keyframes.

    image [B, H, W, 3] in [0, 1]; tri_depth, gt_depth [B, H, W] metres; K [B, 3, 3];
    network = (model, variables) for source="network".
    """
    if source == "tri_depth":
        return normals_from_depth(tri_depth, K)
    if source == "gt_depth":
        if gt_depth is None:
            raise ValueError("normal source 'gt_depth' needs the GT depth")
        return normals_from_depth(gt_depth, K)
    if source == "constant":
        return jnp.broadcast_to(jnp.asarray([0.0, 0.0, -1.0], image.dtype), image.shape)
    if source == "network":
        if network is None:
            raise ValueError("normal source 'network' needs network=(model, variables)")
        model, variables = network
        return model.apply(variables, image)
    raise ValueError(f"unknown normal source {source!r}; use one of {NORMAL_SOURCES}")
