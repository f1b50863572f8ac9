"""IRM variants: per-sample steps, the `grad` outer-loss gradient against finite
differences, the solver's two adjoints, and the registry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_init

from jaxmvd.losses import refinement_loss
from jaxmvd.models import DRN
from jaxmvd.models.irm import IRM_STEPS, VARIANTS, IRMStep

SIZE = (32, 32)


def _inputs(batch, seed=0, size=SIZE, dtype=np.float32):
    rng = np.random.default_rng(seed)
    h, w = size
    image = rng.uniform(0, 1, (batch, h, w, 3))
    normals = rng.normal(size=(batch, h, w, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    depth = rng.uniform(0.5, 4.0, (batch, h, w, 1))
    depth[rng.uniform(size=depth.shape) < 0.2] = 0.0
    conf = np.abs(rng.normal(size=(batch, h, w, 2)))
    gt = rng.uniform(0.5, 4.0, (batch, h, w))
    return tuple(jnp.asarray(x, dtype) for x in (image, normals, depth, conf)), jnp.asarray(gt, dtype)


def _model(irm, **kwargs):
    if irm == "solver_implicit":
        return DRN(irm="solver", iterations=2, config="tiny", solver_adjoint="implicit", **kwargs)
    return DRN(irm=irm, iterations=2, config="tiny", **kwargs)


def test_registry_has_one_step_class_per_variant():
    assert set(IRM_STEPS) | {"none"} == set(VARIANTS)
    assert all(issubclass(c, IRMStep) and c.__doc__ for c in IRM_STEPS.values())
    assert len(set(IRM_STEPS.values())) == len(IRM_STEPS)


@pytest.mark.parametrize("irm", [*VARIANTS, "solver_implicit"])
def test_samples_of_a_batch_do_not_interact(irm):
    """Each sample of [a, b] comes out as it does beside a copy of itself ([a, a], [b, b]): no
    sample sees another (per-sample solves, steps and norms), with one compiled program (a
    batch of 1 would compile a second)."""
    model = _model(irm)
    args, gt = _inputs(2)
    variables = jit_init(model, jax.random.key(0), *(a[:1] for a in args))
    apply = jax.jit(model.apply)
    both = apply(variables, *args)
    alone = [apply(variables, *(jnp.concatenate([a[i:i + 1]] * 2) for a in args)) for i in range(2)]
    for key in ("depth", "log_scale", "irm_cost"):
        joined = np.concatenate([np.asarray(s[key][:, :1]) for s in alone], axis=1)
        np.testing.assert_allclose(both[key], joined, rtol=2e-5, atol=2e-5, err_msg=key)
    np.testing.assert_array_equal(both["irm_converged"],
                                  np.concatenate([s["irm_converged"][:, :1] for s in alone], axis=1))
    loss = lambda out, g: float(refinement_loss(out["depth"], out["log_scale"], g)[0])  # noqa: E731
    # The loss sums over samples: [a, b]'s is half of [a, a]'s plus half of [b, b]'s.
    twice = [loss(alone[i], jnp.concatenate([gt[i:i + 1]] * 2)) for i in range(2)]
    np.testing.assert_allclose(loss(both, gt), (twice[0] + twice[1]) / 2, rtol=1e-5)


def test_grad_outer_loss_gradient_equals_finite_differences_in_float64():
    with jax.enable_x64(True):
        model = DRN(irm="grad", iterations=2, config="tiny")
        args, gt = _inputs(1, dtype=np.float64)
        variables = jit_init(model, jax.random.key(0), *args)
        variables = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), variables)

        def loss(params):
            out = model.apply({"params": params, "batch_stats": variables["batch_stats"]}, *args)
            return refinement_loss(out["depth"], out["log_scale"], gt)[0]

        params = variables["params"]
        assert jax.tree_util.tree_leaves(params)[0].dtype == jnp.float64
        # One compiled program for both (the differences only need its value): compiling the
        # float64 network twice costs more than the gradients it computes on the way.
        value_and_grad = jax.jit(jax.value_and_grad(loss))
        grads = value_and_grad(params)[1]

        def loss_jit(p):
            return value_and_grad(p)[0]

        rng = np.random.default_rng(0)
        eps = 1e-6
        for _ in range(3):
            direction = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape)), params)
            plus = jax.tree.map(lambda p, v: p + eps * v, params, direction)
            minus = jax.tree.map(lambda p, v: p - eps * v, params, direction)
            fd = (loss_jit(plus) - loss_jit(minus)) / (2 * eps)
            analytic = sum(jnp.vdot(g, v) for g, v in zip(jax.tree_util.tree_leaves(grads),
                                                          jax.tree_util.tree_leaves(direction)))
            np.testing.assert_allclose(float(analytic), float(fd), rtol=1e-5)


def test_solver_adjoints_agree_when_converged():
    args, gt = _inputs(1)
    grads, outs = {}, {}
    for adjoint in ("recursive", "implicit"):
        model = DRN(irm="solver", iterations=1, config="tiny", solver_adjoint=adjoint, solver_steps=1000,
                    solver_rtol=1e-3, solver_atol=1e-5, solver_prox=1.0)
        variables = jit_init(model, jax.random.key(0), *args)

        def loss(params, model=model, variables=variables):
            out = model.apply({"params": params, "batch_stats": variables["batch_stats"]}, *args)
            return refinement_loss(out["depth"], out["log_scale"], gt)[0], out

        (_, outs[adjoint]), grads[adjoint] = jax.jit(jax.value_and_grad(loss, has_aux=True))(
            variables["params"])
    assert np.all(outs["implicit"]["irm_converged"]) and np.all(outs["recursive"]["irm_converged"])
    np.testing.assert_allclose(outs["implicit"]["depth"], outs["recursive"]["depth"], rtol=1e-5, atol=1e-5)
    a = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(grads["recursive"]["update_block"])])
    b = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(grads["implicit"]["update_block"])])
    assert np.linalg.norm(a) > 0
    cosine = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    # At a converged solve both give the implicit-function-theorem gradient (to the solver's
    # tolerance: rtol 1e-3 on the iterates).
    assert cosine > 0.999 and abs(np.linalg.norm(b) / np.linalg.norm(a) - 1) < 0.01, cosine


def test_solver_reports_non_convergence():
    args, _ = _inputs(2)
    model = DRN(irm="solver", iterations=2, config="tiny", solver_steps=1, solver_rtol=1e-9,
                solver_atol=1e-12)
    variables = jit_init(model, jax.random.key(0), *args)
    out = jax.jit(model.apply)(variables, *args)
    assert out["irm_converged"].shape == (2, 2) and not np.any(out["irm_converged"])
    learned = DRN(irm="grad", iterations=2, config="tiny")
    assert np.all(jax.jit(learned.apply)(jit_init(learned, jax.random.key(0), *args), *args)["irm_converged"])
