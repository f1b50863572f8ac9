"""The joint stage: RAFT and the DRN fine-tuned together, end to end through the triangulation.

    images -> RAFT flows -> triangulate (closed form, differentiable) -> DRN -> refined depth

The loss is the DRN's refinement loss of the refined depth plus `flow_weight` times the paper's
l_o of the flows (the triangulation residual at GT depth). The DRN loss alone would let RAFT
drift to any flow whose triangulation the DRN happens to refine well; l_o keeps the flows
matches. Gradients reach RAFT through the triangulated depth and its two confidence channels
(residual, sqrt Hessian); the normals (of the triangulated depth, or of the normal net, held
fixed) enter the DRN as a feature only (stop-gradient: their 1/|n| normalisation is undefined
where the depth is flat or missing, and they are not a path we want to teach the flow through).

Not in the reference, which trains the two stages separately (REFERENCE §5). The stage starts
from the flow stage's RAFT and the DRN stage's weights, uses the same train core and loop as
every stage (pmap, resume, non-finite guard), and writes WORKDIR/checkpoints_joint, whose
variables are {"params": {"raft", "drn"}, "batch_stats": {"raft", "drn"}}. Its batches are
not flipped: mirroring a keyframe would need its views mirrored and its poses conjugated too.
"""

from __future__ import annotations

import jax
import optax

from jaxmvd.checkpoint import JOINT_PARTS as PARTS
from jaxmvd.losses import refinement_loss, triangulation_loss
from jaxmvd.models.drn import DRN
from jaxmvd.models.raft import RAFT
from jaxmvd.pipeline.keyframe import drn_inputs, is_scale_free, triangulate_keyframe
from jaxmvd.pipeline.normals import keyframe_normals
from jaxmvd.train.raft import keyframe_flows, raft_optimizer
from jaxmvd.train.settings import JointSettings


def joint_optimizer(j: JointSettings) -> optax.GradientTransformation:
    """RAFT: the reference's fine-tuning optimiser (AdamW, one-cycle, clipping 1.0) at a low peak;
    the DRN: Adam with cosine decay. Each network's gradient is clipped or not on its own."""
    drn = optax.adam(optax.cosine_decay_schedule(j.drn_learning_rate, max(j.steps, 1)))
    raft = raft_optimizer(j.raft_learning_rate, max(j.steps, 2))

    def labels(params):
        return {part: jax.tree.map(lambda _, p=part: p, params[part]) for part in PARTS}

    return optax.multi_transform({"raft": raft, "drn": drn}, labels)


def joint_loss_fn(raft: RAFT, drn: DRN, *, iters: int, normal_source: str = "tri_depth", normal_network=None,
                  kind: str = "laplace", error: str = "absolute", flow_weight: float = 1.0,
                  gamma: float = 0.8):
    """The joint `loss_fn(params, batch_stats, batch)` for the train core.

    batch: images [B, V+1, H, W, 3] in [0, 255] (keyframe first), gt_depth [B, H, W], K [B, 3, 3],
    rel_poses [B, V, 4, 4]. Both terms are sums over the batch normalised by H W (as the DRN
    loss and l_o each are), so device shares are summed. Metrics: the DRN's per-iteration
    losses L_k and the two terms (drn_loss, flow_loss).
    """
    flows_of = keyframe_flows(raft, iters)

    def loss_fn(params, batch_stats, batch):
        images, gt = batch["images"], batch["gt_depth"]
        flows, raft_stats = flows_of(params["raft"], batch_stats["raft"], images)
        flow_loss = triangulation_loss(flows, gt, batch["K"], batch["rel_poses"], gamma)
        tri, _ = triangulate_keyframe(flows[-1], batch["K"], batch["rel_poses"],
                                      scale_free=is_scale_free(drn.depth_scale))
        normals = jax.lax.stop_gradient(
            keyframe_normals(normal_source, images[:, 0] / 255.0, tri.depth, batch["K"], gt, normal_network))
        x = drn_inputs({"images": images}, tri, normals)
        out, updates = drn.apply({"params": params["drn"], "batch_stats": batch_stats["drn"]}, x["image"],
                                 x["normals"], x["tri_depth"], x["confidence"], train=True,
                                 mutable=["batch_stats"])
        drn_loss, per_iter = refinement_loss(out["depth"], out["log_scale"], gt, kind=kind, error=error)
        metrics = {"loss_per_iteration": per_iter, "flow_loss": flow_loss, "drn_loss": drn_loss}
        return drn_loss + flow_weight * flow_loss, ({"raft": raft_stats, "drn": updates["batch_stats"]},
                                                   metrics)

    return loss_fn


__all__ = ["joint_loss_fn", "joint_optimizer"]
