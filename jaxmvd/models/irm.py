"""Iterative refinement module (IRM) steps: one pure update of the feature h, scanned K times.

Every variant maps (h_k, d_k, m_k) and the fixed low-resolution triangulation inputs
c = [d_tri, rho, sigma_H] to (h_{k+1}, d_{k+1}, m_{k+1}) and reports the weighted least-squares
cost C(h) = sum_p valid_p * w_p * (D_p(h) - d_tri_p)^2 before and after the update, with the
weights w = W(h_k) of that step. The variants are small step classes behind `IRM_STEPS`
({name: class}); they share the decoders of `IRMStep` (depth D, convex mask, LS weights W) and
differ only in `update`:

| name        | update of h                                   | gradients stop                      |
| ----------- | --------------------------------------------- | ----------------------------------- |
| `surrogate` | the reference code's learned residual (§3.4)  | nowhere (weight-compatible, drn.ckpt) |
| `grad`      | GRU(h, [grad_h C(h), d, c]), `jax.grad`       | nowhere: second order through grad C |
| `grad_fo`   | as `grad`                                     | at grad C (`stop_gradient`)          |
| `solver`    | optimistix minimiser of C + prox, per sample  | per the adjoint (below)              |
| `none`      | no step (K = 0, the paper's "w/o IRM")         | -                                   |

In `grad`, `grad_fo` and `solver`, W and the decoder's parameters are the LS problem's
constants within a step: the inner gradient is 2 w (D(h) - d_tri) dD/dh, as the paper's C.
Pixels without a triangulated depth (d_tri = 0) carry no information and are left out of C.
Every step works per sample: nothing in it couples the samples of a batch.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from jaxmvd.models.layers import Conv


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
    """The shared part of every IRM step (decoders D, mask, W; C before and after); a variant
    subclasses it and implements `update`. Used under `nn.scan` with parameters shared by all
    K steps. Outputs (h, d, m) and (h, d, m, costs [B, 2], converged [B])."""

    hidden: int = 96
    head: int = 64
    mask_head: int = 256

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
        problem = LSProblem(depth_decoder.variables["params"], w, target, valid, self.head)
        h, converged = self.update(h, d, m, lowres, w, problem)
        d = depth_decoder(h)
        m = mask_decoder(h)
        cost_after = ls_cost(d, w, target, valid)
        costs = jnp.stack([mean_cost(cost_before, valid), mean_cost(cost_after, valid)], axis=-1)
        return (h, d, m), (h, d, m, costs, converged)

    def update(self, h, d, m, lowres, w, problem):
        """(h_{k+1}, converged [B] bool) of one step."""
        raise NotImplementedError


class LSProblem:
    """The step's weighted LS problem C(h) with its constants (decoder parameters, W, d_tri)."""

    def __init__(self, decoder_params, weight, target, valid, head: int):
        self.args = (decoder_params, weight, target, valid)
        self.head = head

    def cost(self, h):
        """C summed over the batch (its gradient w.r.t. h is per sample: C is a sum of them)."""
        return decoder_cost(self.args[0], h, *self.args[1:], head=self.head)

    def grad(self, h):
        return jax.grad(self.cost)(h)


class SurrogateStep(IRMStep):
    """The reference code's update (REFERENCE §3.4): a GRU whose candidate is scaled by the
    weighted triangulation residual w (d_tri - d). Nothing is held fixed; weight-compatible with
    the released drn.ckpt."""

    def update(self, h, d, m, lowres, w, problem):
        target = lowres[..., :1]
        x = jnp.concatenate([d, m, lowres], axis=-1)
        hx = jnp.concatenate([h, x], axis=-1)
        z = nn.sigmoid(Conv(self.hidden, 3, name="convz")(hx))
        r = nn.sigmoid(Conv(self.hidden, 3, name="convr")(hx))
        # q sees neither the triangulation nor the confidences (pitfall 3): 241 channels.
        q = jnp.tanh(Conv(self.hidden, 3, name="convq")(jnp.concatenate([r * h, d, m], axis=-1)))
        return (1 - z) * h + z * q * w * (target - d), _all_converged(h)


class GradStep(IRMStep):
    """The paper's IRM: h_{k+1} = GRU(h_k, [g_k, d_k, c]) with g_k = grad_h C(h_k) by `jax.grad`
    (W and D's parameters fixed inside C). Training differentiates through g_k: second order."""

    first_order: bool = False

    def update(self, h, d, m, lowres, w, problem):
        g = problem.grad(h)
        if self.first_order:
            g = jax.lax.stop_gradient(g)
        h_next = ConvGRU(self.hidden, name="gru")(h, jnp.concatenate([g, d, lowres], axis=-1))
        return h_next, _all_converged(h)


class GradFOStep(GradStep):
    """As `grad`, with g_k under `stop_gradient` in training (first order: no Hessian-vector
    products in the backward pass). Same parameters as `grad`."""

    first_order: bool = True


ADJOINTS = ("recursive", "implicit")


class SolverStep(IRMStep):
    """No learned update: minimise C(y) + prox/2 |y - h_k|^2 over y per sample with optimistix's
    nonlinear CG, from y = h_k. The proximal term makes the minimiser unique (C alone is flat
    along the many directions of h that D ignores: 1 target per pixel, `hidden` channels), so
    that the implicit function theorem applies. Gradients reach D, W and h_k through the
    adjoint: "recursive" = optimistix's RecursiveCheckpointAdjoint (backprop through the
    unrolled solver steps), "implicit" = ImplicitAdjoint (the IFT at the solution, the Hessian
    solved matrix-free by CG). A sample whose solve did not converge within `max_steps` is
    reported in `converged` (never silently accepted)."""

    max_steps: int = 4
    rtol: float = 1e-4
    atol: float = 1e-6
    # 1.0: with 1e-2 the IFT's CG solve broke down in float32 (condition number ~1e4+, NaN).
    prox: float = 1.0
    adjoint: str = "recursive"

    def update(self, h, d, m, lowres, w, problem):
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"unknown solver adjoint {self.adjoint!r}; use one of {ADJOINTS}")
        if self.adjoint == "implicit":
            # The Hessian of C + prox is symmetric positive definite: CG, matrix-free.
            adjoint = optx.ImplicitAdjoint(linear_solver=lx.CG(rtol=1e-6, atol=1e-8, max_steps=200))
        else:
            adjoint = optx.RecursiveCheckpointAdjoint()
        solver = optx.NonlinearCG(rtol=self.rtol, atol=self.atol)
        head, prox = problem.head, self.prox

        def objective(y, args):
            params, w1, t1, v1, y0 = args
            c = decoder_cost(params, y[None], w1[None], t1[None], v1[None], head=head)
            return c + 0.5 * prox * jnp.sum(jnp.square(y - y0))

        def solve_one(h1, w1, t1, v1):
            sol = optx.minimise(objective, solver, h1, (problem.args[0], w1, t1, v1, h1),
                                max_steps=self.max_steps, throw=False, adjoint=adjoint,
                                tags=frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag}))
            return sol.value, sol.result == optx.RESULTS.successful

        # One solve per sample: its step sizes and CG directions never depend on the other
        # samples of the batch (or on how pmap shards it).
        _, w_, t_, v_ = problem.args
        return jax.vmap(solve_one)(h, w_, t_, v_)


def _all_converged(h):
    return jnp.ones(h.shape[:1], bool)


IRM_STEPS: dict[str, type[IRMStep]] = {
    "surrogate": SurrogateStep, "grad": GradStep, "grad_fo": GradFOStep, "solver": SolverStep,
}
VARIANTS = (*IRM_STEPS, "none")
