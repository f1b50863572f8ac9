"""Iterative refinement module (IRM) steps: one pure update of the feature h, scanned K times.

Every variant maps (h_k, d_k, m_k) and the fixed low-resolution triangulation inputs
c = [d_tri, rho, sigma_H] to (h_{k+1}, d_{k+1}, m_{k+1}) and reports the weighted least-squares
cost C(h) = sum_p valid_p * w_p * (D_p(h) - d_tri_p)^2 before and after the update, with the
weights w = W(h_k) of that step:

- "surrogate": the reference code's learned update (REFERENCE §3.4), weight-compatible with drn.ckpt.
- "grad": the paper's update, h_{k+1} = GRU(h_k, [grad_h C(h_k), d_k, c]) with the gradient from
  `jax.grad`; training differentiates through it (second order).
- "grad_fo": as "grad" with the inner gradient under stop_gradient (first order).
- "solver": no learned update; `solver_steps` nonlinear-CG steps of optimistix on C, trained
  through optimistix's RecursiveCheckpointAdjoint.

In "grad" and "solver" the weights w are the LS problem's constants: the inner gradient is taken
through D only, 2 w (D(h) - d_tri) dD/dh, as the paper's C and REFERENCE §3.4 describe it.
Pixels without a triangulated depth (d_tri = 0) carry no information and are left out of C.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import optimistix as optx

from jaxmvd.models.layers import Conv

VARIANTS = ("surrogate", "grad", "grad_fo", "solver", "none")


class Head(nn.Module):
    """conv3x3 -> ReLU -> conv1x1 (all decoders of the DRN)."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, x):
        return Conv(self.out, 1, name="conv2")(nn.relu(Conv(self.hidden, 3, name="conv1")(x)))


def ls_cost(depth, weight, target, valid):
    """Per-sample sum_p valid * w * (depth - target)^2 over [B, h, w, 1] maps -> [B]."""
    return jnp.sum(valid * weight * jnp.square(depth - target), axis=(1, 2, 3))


def decoder_cost(decoder_params, h, weight, target, valid, head: int = 64):
    """C(h) = sum_p valid * w * (D(h) - d_tri)^2 over the batch, D the update block's depth decoder
    as a pure function of h ([B, h, w, hidden]); `jax.grad` of it w.r.t. h is the paper's IRM input."""
    depth = Head(head, 1, parent=None).apply({"params": decoder_params}, h)
    return jnp.sum(ls_cost(depth, weight, target, valid))


def mean_cost(cost, valid):
    """C per valid pixel, for reporting (guard: no valid pixel gives 0, not 0/0)."""
    return cost / jnp.maximum(jnp.sum(valid, axis=(1, 2, 3)), 1.0)


class ConvGRU(nn.Module):
    """3x3 convolutional GRU (the gates of the paper's IRM)."""

    hidden: int

    @nn.compact
    def __call__(self, h, x):
        hx = jnp.concatenate([h, x], axis=-1)
        z = nn.sigmoid(Conv(self.hidden, 3, name="convz")(hx))
        r = nn.sigmoid(Conv(self.hidden, 3, name="convr")(hx))
        q = jnp.tanh(Conv(self.hidden, 3, name="convq")(jnp.concatenate([r * h, x], axis=-1)))
        return (1 - z) * h + z * q


class IRMStep(nn.Module):
    """One IRM update; used under `nn.scan` with the parameters shared by all steps."""

    variant: str
    hidden: int = 96
    head: int = 64
    mask_head: int = 256
    solver_steps: int = 4

    @nn.compact
    def __call__(self, carry, _, lowres):
        h, d, m = carry
        target = lowres[..., :1]
        valid = (target > 0).astype(h.dtype)
        depth_decoder = Head(self.head, 1, name="depth_decoder")
        mask_decoder = Head(self.mask_head, m.shape[-1], name="cvx_mask_decoder")
        # W is computed from h_k, before the update (REFERENCE pitfall 4).
        w = nn.sigmoid(Head(self.head, 1, name="weighted_ls_decoder")(h))
        d_at_h = depth_decoder(h)
        cost_before = ls_cost(d_at_h, w, target, valid)

        if self.variant == "surrogate":
            x = jnp.concatenate([d, m, lowres], axis=-1)
            hx = jnp.concatenate([h, x], axis=-1)
            z = nn.sigmoid(Conv(self.hidden, 3, name="convz")(hx))
            r = nn.sigmoid(Conv(self.hidden, 3, name="convr")(hx))
            # q sees neither the triangulation nor the confidences (pitfall 3): 241 channels.
            q = jnp.tanh(Conv(self.hidden, 3, name="convq")(jnp.concatenate([r * h, d, m], axis=-1)))
            h = (1 - z) * h + z * q * w * (target - d)
        elif self.variant in ("grad", "grad_fo", "solver"):
            # C as a pure function of h, with this step's (fixed) decoder parameters and weights.
            args = (depth_decoder.variables["params"], w, target, valid)
            cost = functools.partial(decoder_cost, head=self.head)
            if self.variant == "solver":
                solver = optx.NonlinearCG(rtol=1e-6, atol=1e-9)
                h = optx.minimise(lambda y, a: cost(a[0], y, *a[1:]), solver, h, args,
                                  max_steps=self.solver_steps, throw=False,
                                  adjoint=optx.RecursiveCheckpointAdjoint()).value
            else:
                g = jax.grad(cost, argnums=1)(*args[:1], h, *args[1:])
                if self.variant == "grad_fo":
                    g = jax.lax.stop_gradient(g)
                h = ConvGRU(self.hidden, name="gru")(h, jnp.concatenate([g, d, lowres], axis=-1))
        else:
            raise ValueError(f"unknown IRM variant {self.variant!r}; expected one of {VARIANTS[:-1]}")

        d = depth_decoder(h)
        m = mask_decoder(h)
        cost_after = ls_cost(d, w, target, valid)
        costs = jnp.stack([mean_cost(cost_before, valid), mean_cost(cost_after, valid)], axis=-1)
        return (h, d, m), (h, d, m, costs)
