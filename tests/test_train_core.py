"""The shared train core: a pmap step on 4 fake devices equals a single-device step on the same
global batch (DRN with synchronised BatchNorm, RAFT), and a non-finite step changes nothing."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import jit_init

from jaxmvd.models import DRN, RAFT
from jaxmvd.train import (
    NonFiniteError,
    check_finite,
    create_train_state,
    drn_loss_fn,
    loss_gradient,
    make_train_step,
    raft_loss_fn,
    replicate,
    shard,
    unreplicate,
)

DEVICES = 4
# SGD with momentum, not Adam: Adam turns the round-off-sized gradients of a conv bias that a
# BatchNorm follows (zero in exact arithmetic) into full learning-rate steps of random sign, so
# the comparison would test round-off, not the step.
_SGD = optax.sgd(0.1, momentum=0.9)


def _drn_batch(b=4, size=(32, 32), seed=0):
    rng = np.random.default_rng(seed)
    h, w = size
    tri = rng.uniform(0.5, 4.0, (b, h, w, 1)).astype(np.float32)
    tri[rng.uniform(size=tri.shape) < 0.2] = 0.0
    normals = rng.normal(size=(b, h, w, 3)).astype(np.float32)
    return {"image": rng.uniform(0, 1, (b, h, w, 3)).astype(np.float32),
            "normals": normals / np.linalg.norm(normals, axis=-1, keepdims=True),
            "tri_depth": tri, "confidence": np.abs(rng.normal(size=(b, h, w, 2))).astype(np.float32),
            "gt_depth": rng.uniform(0.5, 4.0, (b, h, w)).astype(np.float32)}


def _assert_trees_close(a, b, start, leaf_tol=0.1, tree_tol=0.03):
    """The changes a - start and b - start agree in norm: leaf by leaf to `leaf_tol` of the
    leaf's change, and over the whole tree to `tree_tol`.

    Float32 round-off differs between the two (other reduction orders, BatchNorm's variance from
    cross-device means), and the step amplifies it: on an AVX-512 CPU, perturbing the image by
    1e-6 (relative) moves a BatchNorm leaf of the tiny DRN's single-device step by up to 2.8 %,
    and the pmap step differs from it by up to 2.9 % per leaf and 0.7 % over the tree; with
    BatchNorm not synchronised across devices it differs by 1,360 % and 320 %. The 1e-6 floor
    covers the conv biases that a BatchNorm follows (their gradient is 0 up to round-off)."""
    total, size = [], []
    leaves = zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b), jax.tree.leaves(start))
    for (path, x), y, x0 in leaves:
        dx, dy = (np.asarray(v, np.float64) - np.asarray(x0, np.float64) for v in (x, y))
        diff, norm = np.linalg.norm(dx - dy), np.linalg.norm(dy)
        assert diff <= leaf_tol * norm + 1e-6 * np.sqrt(dy.size), (jax.tree_util.keystr(path), diff, norm)
        total.append(diff ** 2)
        size.append(norm ** 2)
    diff, norm = np.sqrt(sum(total)), np.sqrt(sum(size))
    assert diff <= tree_tol * norm + 1e-6, (diff, norm)


def _one_step_both_ways(make_loss_fn, optimizer, variables, batch, reduction, single=None):
    single = single or make_train_step(make_loss_fn(None), optimizer, loss_reduction=reduction, donate=False)
    s_state, s_metrics = single(create_train_state(variables, optimizer), batch)
    devices = jax.local_devices()[:DEVICES]
    parallel = make_train_step(make_loss_fn("batch"), optimizer, axis_name="batch", loss_reduction=reduction,
                               donate=False, devices=devices)
    p_state, p_metrics = parallel(replicate(create_train_state(variables, optimizer), devices),
                                  shard(batch, DEVICES))
    return (s_state, s_metrics), (unreplicate(p_state), unreplicate(p_metrics))


@pytest.fixture(scope="module")
def drn_step():
    """(model, variables, batch, single-device train step): the step is compiled once, for the
    pmap comparison and the non-finite check both."""
    model = DRN(irm="surrogate", iterations=1, config="tiny")
    batch = _drn_batch(size=(64, 64))
    variables = jit_init(model, jax.random.key(0), *(batch[k][:1] for k in ("image", "normals", "tri_depth",
                                                                         "confidence")))
    step = make_train_step(drn_loss_fn(model), _SGD, loss_reduction="sum", donate=False)
    return model, variables, batch, step


def test_drn_pmap_step_equals_single_device_step(drn_step):
    assert jax.local_device_count() >= DEVICES, "conftest fakes 4 CPU devices"
    model, variables, batch, single = drn_step
    (s, sm), (p, pm) = _one_step_both_ways(
        lambda axis: drn_loss_fn(model.clone(axis_name=axis)), _SGD, variables, batch, "sum", single)
    np.testing.assert_allclose(pm["loss"], sm["loss"], rtol=1e-5)
    assert int(p.step) == int(s.step) == 1
    _assert_trees_close(p.params, s.params, variables["params"])
    _assert_trees_close(p.batch_stats, s.batch_stats, variables["batch_stats"])
    _assert_trees_close(p.opt_state, s.opt_state, jax.tree.map(np.zeros_like, s.opt_state))
    # The synchronised statistics moved: they are the global batch's, not one device's quarter.
    first = jax.tree.leaves(variables["batch_stats"])[0]
    assert not np.allclose(jax.tree.leaves(p.batch_stats)[0], first)


@pytest.mark.slow  # RAFT's train step compiled twice (one device, pmap): ~80 s here
def test_raft_pmap_step_equals_single_device_step():
    model = RAFT("small")
    rng = np.random.default_rng(1)
    batch = {"image1": rng.uniform(0, 255, (4, 32, 32, 3)).astype(np.float32),
             "image2": rng.uniform(0, 255, (4, 32, 32, 3)).astype(np.float32),
             "flow": rng.normal(size=(4, 32, 32, 2)).astype(np.float32),
             "valid": np.ones((4, 32, 32), np.float32)}
    variables = jit_init(model, jax.random.key(0), batch["image1"][:1], batch["image2"][:1], iters=1)
    (s, sm), (p, pm) = _one_step_both_ways(
        lambda axis: raft_loss_fn(model.clone(axis_name=axis), "sequence", iters=2),
        _SGD, variables, batch, "mean")
    np.testing.assert_allclose(pm["loss"], sm["loss"], rtol=1e-5)
    _assert_trees_close(p.params, s.params, variables["params"])
    _assert_trees_close(p.opt_state, s.opt_state, jax.tree.map(np.zeros_like, s.opt_state))


def test_nonfinite_step_leaves_the_state_and_raises(drn_step):
    _, variables, batch, step = drn_step
    state = create_train_state(variables, _SGD)
    bad = dict(batch, image=batch["image"] * np.float32("nan"))
    new, metrics = step(state, bad)
    assert not bool(metrics["finite"])
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), new, state)
    with pytest.raises(NonFiniteError, match="step 7"):
        check_finite(jax.device_get(metrics), 7)
    good, metrics = step(state, batch)
    assert bool(metrics["finite"]) and int(good.step) == 1
    assert jnp.isfinite(metrics["loss"])


def _toy_loss(params, batch_stats, batch):
    err = batch["x"] @ params["w"] + params["b"] - batch["y"]
    loss = jnp.mean(err ** 2)
    return loss, (batch_stats, {"max_err": jnp.max(jnp.abs(err))})


def test_split_step_is_the_fused_step_in_two_programs():
    rng = np.random.default_rng(0)
    batches = [{"x": rng.normal(size=(8, 3)).astype(np.float32),
                "y": rng.normal(size=(8, 1)).astype(np.float32)} for _ in range(3)]
    variables = {"params": {"w": jnp.ones((3, 1)), "b": jnp.zeros((1, 1))}}
    opt = optax.adam(1e-2)
    fused = make_train_step(_toy_loss, opt, donate=False)
    split = make_train_step(_toy_loss, opt, donate=False, split=True)
    a = b = create_train_state(variables, opt)
    for batch in batches:
        a, ma = fused(a, batch)
        b, mb = split(b, batch)
        assert set(ma) == set(mb) == {"max_err", "loss", "grad_norm", "finite"}
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7), (a, ma), (b, mb))
    assert int(b.step) == 3
    # loss_gradient gives the split step's loss and gradient (the IRM comparison's pairs use it).
    (loss, _), grads = loss_gradient(_toy_loss)(b.params, b.batch_stats, batches[0])
    _, metrics = split(b, batches[0])
    np.testing.assert_allclose(loss, metrics["loss"])
    np.testing.assert_allclose(optax.tree.norm(grads), metrics["grad_norm"], rtol=1e-6)
    # The non-finite guard holds in two programs too.
    bad = dict(batches[0], x=batches[0]["x"] * np.float32("nan"))
    new, metrics = split(b, bad)
    assert not bool(metrics["finite"])
    jax.tree.map(np.testing.assert_array_equal, new, b)
    with pytest.raises(ValueError, match="one device"):
        make_train_step(_toy_loss, opt, axis_name="batch", split=True)


def test_the_compilation_cache_folder_is_keyed_by_the_host_instruction_set(tmp_path):
    """XLA:CPU executables are compiled for the host's CPU, and JAX's cache keys do not say which:
    hosts with other CPU flags get other folders, the same host the same one (this run's too)."""
    from jaxmvd.xla_cache import _cpu_flags, host_cache_dir, host_key

    avx2, avx512 = "fpu sse2 avx avx2 fma", "fpu sse2 avx avx2 fma avx512f avx512bw"
    assert host_cache_dir(tmp_path, avx2) != host_cache_dir(tmp_path, avx512)
    assert host_cache_dir(tmp_path, avx2) == host_cache_dir(tmp_path, avx2)
    assert Path(host_cache_dir(tmp_path, avx2)).parent == tmp_path
    assert _cpu_flags() and host_key() == host_key(_cpu_flags())
    assert Path(jax.config.jax_compilation_cache_dir).name == host_key()
