""""Runs unchanged on GPU and TPU", checked without either: the keyframe predictor (images and
poses to depth and sigma, every inference-only step inside) and the DRN train step lower for
`cuda` and `tpu` with `jax.export`, and the exported modules hold no host callback and no
CPU-only kernel."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import jit_init

from jaxmvd.models import DRN, RAFT
from jaxmvd.pipeline import RaftFlow, make_keyframe_predictor, post_settings
from jaxmvd.train.core import create_train_state, make_train_step
from jaxmvd.train.drn import drn_loss_fn

PLATFORMS = ("cuda", "tpu")
SIZE = (64, 96)
# Custom-call targets that run on the host or exist only in XLA:CPU: Python callbacks
# (jax.pure_callback, io_callback, jax.debug), LAPACK and DUCC FFT kernels, CPU-only FFI calls.
HOST_ONLY = re.compile(r"callback|lapack|ducc|cpu", re.IGNORECASE)


def custom_call_targets(text: str) -> set[str]:
    """The custom-call targets of a StableHLO module's text."""
    return set(re.findall(r'call_target_name\s*=\s*"([^"]+)"', text)) | set(
        re.findall(r"stablehlo\.custom_call\s+@([\w.]+)", text))


def host_only_calls(text: str) -> set[str]:
    return {t for t in custom_call_targets(text) if HOST_ONLY.search(t)}


def _drn(irm):
    model = DRN(irm=irm, iterations=2, config="tiny", depth_scale="median", relative_log_scale=True)
    z = jnp.zeros((1, *SIZE, 3))
    return model, jit_init(model, jax.random.key(1), z, z, jnp.ones((1, *SIZE, 1)), jnp.zeros((1, *SIZE, 2)))


def test_a_host_callback_is_detected():
    """The check can fail: a Python callback is found in the function's module lowered here; and
    `jax.export` itself refuses one, for the CPU and for cuda alike."""
    def f(x):
        return jax.pure_callback(np.sin, jax.ShapeDtypeStruct(x.shape, x.dtype), x) + 1.0

    assert host_only_calls(jax.jit(f).lower(jnp.zeros(3)).as_text())
    for platforms in (("cpu",), ("cuda",)):
        with pytest.raises((NotImplementedError, ValueError)):
            jax.export.export(jax.jit(f), platforms=platforms)(jnp.zeros(3))


@pytest.mark.parametrize("irm", ["solver"])  # optimistix inside; the train step below has jax.grad's
def test_the_keyframe_predictor_exports_for_gpu_and_tpu(irm):
    z = jnp.zeros((1, *SIZE, 3))
    raft_model = RAFT("small")
    raft = RaftFlow(raft_model, jit_init(raft_model, jax.random.key(0), z, z, iters=1), iters=2)
    model, variables = _drn(irm)
    post = post_settings(keep_triangulation=0.2, triangulation_sigma=1.0, sigma_relative=True,
                         sigma_scale=1.2)
    predict = make_keyframe_predictor(model, variables, raft, flip=True, post=post)
    args = (variables, raft.variables, jnp.zeros((5, *SIZE, 3)), jnp.eye(3), jnp.tile(jnp.eye(4), (4, 1, 1)),
            post)
    exported = jax.export.export(predict.jitted, platforms=PLATFORMS)(*args)
    assert exported.platforms == PLATFORMS
    text = exported.mlir_module()
    assert not host_only_calls(text), custom_call_targets(text)
    names = {"depth", "log_scale", "kept_triangulation", "depth_range", "flows"}
    out_shapes = jax.tree.unflatten(exported.out_tree, exported.out_avals)
    assert names <= set(out_shapes) and out_shapes["depth"].shape == (3, *SIZE)


def test_the_drn_train_step_exports_for_gpu_and_tpu():
    model, variables = _drn("grad")
    batch = {"image": jnp.zeros((2, *SIZE, 3)), "normals": jnp.zeros((2, *SIZE, 3)),
             "tri_depth": jnp.ones((2, *SIZE, 1)), "confidence": jnp.zeros((2, *SIZE, 2)),
             "gt_depth": jnp.ones((2, *SIZE))}
    state = create_train_state(variables, optax.adam(1e-4))
    step = make_train_step(drn_loss_fn(model, error="relative"), optax.adam(1e-4), loss_reduction="sum",
                           donate=False)
    exported = jax.export.export(step, platforms=PLATFORMS)(state, batch)
    text = exported.mlir_module()
    assert not host_only_calls(text), custom_call_targets(text)
