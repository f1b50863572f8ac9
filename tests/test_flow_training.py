"""Flow losses and RAFT train steps (no torch needed)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_init

from jaxmvd.data import SyntheticSequence, build_sample
from jaxmvd.geometry import flow_from_depth
from jaxmvd.losses import sequence_loss, triangulation_loss
from jaxmvd.models import RAFT
from jaxmvd.train import create_train_state, make_raft_train_step, raft_optimizer


def _triangulation_batch(size=(64, 96)):
    seq = SyntheticSequence(num_frames=5, size=size, seed=4)
    sample = build_sample(seq, 2, [0, 4], size)
    gt_flows = jax.vmap(flow_from_depth, in_axes=(None, None, 0))(sample["gt_depth"], sample["K"],
                                                                  sample["rel_poses"])
    batch = {k: jnp.asarray(sample[k])[None] for k in ("images", "gt_depth", "K", "rel_poses")}
    return batch, gt_flows[None]


def test_triangulation_loss_zero_at_induced_flow():
    batch, gt_flows = _triangulation_batch()
    flows = jnp.stack([gt_flows] * 3)  # 3 iterations
    zero = triangulation_loss(flows, batch["gt_depth"], batch["K"], batch["rel_poses"])
    assert float(zero) < 1e-9
    noisy = flows + jax.random.normal(jax.random.key(0), flows.shape)
    value, grad = jax.value_and_grad(triangulation_loss)(
        noisy, batch["gt_depth"], batch["K"], batch["rel_poses"])
    assert float(value) > 1e-4 and bool(jnp.isfinite(grad).all())
    # Iteration weights 0.8^(M-j), normalised: a perfect last iteration lowers the loss.
    better = noisy.at[-1].set(flows[-1])
    assert float(triangulation_loss(better, batch["gt_depth"], batch["K"], batch["rel_poses"])) < float(value)


def test_sequence_loss_hand_computed():
    gt = jnp.zeros((1, 2, 2, 2))
    flows = jnp.stack([jnp.ones_like(gt), 2 * jnp.ones_like(gt)])
    valid = jnp.array([[[1.0, 1.0], [0.0, 1.0]]])
    # per-iteration means over 8 entries with 6 valid: 6/8 * 1 and 6/8 * 2; weights 0.8, 1
    assert float(sequence_loss(flows, gt, valid)) == pytest.approx(0.8 * 0.75 + 1.0 * 1.5)


@pytest.mark.parametrize("loss", ["sequence", "triangulation"])
def test_train_step_lowers_loss(loss):
    model = RAFT("small")
    batch, gt_flows = _triangulation_batch()
    if loss == "sequence":
        batch = {"image1": batch["images"][:, 0], "image2": batch["images"][:, 1],
                 "flow": gt_flows[:, 0], "valid": jnp.ones(gt_flows.shape[:1] + gt_flows.shape[2:4])}
    im = batch["image1"] if loss == "sequence" else batch["images"][:, 0]
    variables = jit_init(model, jax.random.key(0), im, im, iters=1)
    optimizer = raft_optimizer(learning_rate=2e-4, total_steps=20)
    step = make_raft_train_step(model, optimizer, loss=loss, iters=2)
    state = create_train_state(variables, optimizer)
    losses = []
    for _ in range(6):
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]
    assert int(state.step) == 6


@pytest.mark.slow  # RAFT and the DRN compiled together, forward and backward: ~90 s here
def test_joint_loss_reaches_raft_through_the_triangulation():
    """With l_o off, the DRN loss alone gives RAFT a finite, non-zero gradient (through the
    triangulated depth and its confidences), also when one view has zero parallax."""
    from jaxmvd.checkpoint import joint_variables
    from jaxmvd.models import DRN
    from jaxmvd.train.joint import joint_loss_fn

    batch, _ = _triangulation_batch()
    # A third view at the keyframe's own pose: zero parallax everywhere.
    batch["images"] = jnp.concatenate([batch["images"], batch["images"][:, :1]], axis=1)
    batch["rel_poses"] = jnp.concatenate([batch["rel_poses"], jnp.eye(4)[None, None]], axis=1)
    raft, drn = RAFT("small"), DRN(irm="surrogate", iterations=1, config="tiny")
    im = batch["images"][:, 0]
    h, w = im.shape[1:3]
    raft_vars = jit_init(raft, jax.random.key(0), im, im, iters=1)
    drn_vars = jit_init(drn, jax.random.key(1), im / 255.0, jnp.zeros((1, h, w, 3)),
                        jnp.ones((1, h, w, 1)), jnp.ones((1, h, w, 2)))
    v = joint_variables(raft_vars, drn_vars)
    loss_fn = joint_loss_fn(raft, drn, iters=2, flow_weight=0.0)
    grad_fn = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))  # eager, the backward pass takes minutes
    (loss, (_, metrics)), grads = grad_fn(v["params"], v["batch_stats"], batch)
    assert np.isfinite(float(loss)) and float(loss) == pytest.approx(float(metrics["drn_loss"]))
    for part in ("raft", "drn"):
        leaves = jax.tree.leaves(grads[part])
        assert all(bool(jnp.isfinite(g).all()) for g in leaves), part
        assert sum(float(jnp.abs(g).sum()) for g in leaves) > 0, part
