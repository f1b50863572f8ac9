"""DRN: architecture, parity with a PyTorch build of the reference, weight import, IRM variants,
gradients, loss."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_init

from jaxmvd.losses import iteration_weights, keyframe_scale_loss, refinement_loss
from jaxmvd.models import DRN
from jaxmvd.models import drn as drn_lib
from jaxmvd.models.irm import IRM_STEPS, VARIANTS, decoder_cost
from jaxmvd.models.layers import convex_upsample


def _inputs(batch=1, size=(64, 64), seed=0, depth=None):
    rng = np.random.default_rng(seed)
    h, w = size
    image = rng.uniform(0, 1, (batch, h, w, 3)).astype(np.float32)
    normals = rng.normal(size=(batch, h, w, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    if depth is None:
        depth = rng.uniform(0.5, 4.0, (batch, h, w, 1)).astype(np.float32)
        depth[rng.uniform(size=depth.shape) < 0.2] = 0.0  # some pixels without triangulation
    conf = np.abs(rng.normal(size=(batch, h, w, 2))).astype(np.float32)
    return tuple(jnp.asarray(x) for x in (image, normals, depth, conf))


# --- architecture ---------------------------------------------------------------------------------

def test_parameter_count_is_the_reference():
    assert drn_lib.parameter_count("surrogate") == 39_189_764
    # "none" is the same network without the update block (999,442 parameters, REFERENCE §3.10).
    assert drn_lib.parameter_count("none") == 39_189_764 - 999_442


@pytest.mark.parametrize("size", [(240, 320), (208, 272)])
@pytest.mark.parametrize("irm", VARIANTS)
def test_output_shapes(irm, size):
    k = 3
    model = DRN(irm=irm, iterations=k)
    args = _inputs(2, size)
    variables = drn_lib.variable_shapes(irm, size=size)
    out = jax.eval_shape(model.apply, variables, *args)
    n = 1 if irm == "none" else k + 1
    assert out["depth"].shape == (n, 2, *size, 1)
    assert out["log_scale"].shape == (n, 2, *size, 1)
    assert out["irm_cost"].shape == (n - 1, 2, 2)
    assert out["depth"].dtype == jnp.float32


def test_bad_inputs_raise():
    image, normals, depth, conf = _inputs(1, (64, 64))
    model = DRN(iterations=1, config="tiny")
    with pytest.raises(ValueError, match="divisible by 16"):
        jax.eval_shape(model.init, jax.random.key(0), image[:, :56], normals[:, :56], depth[:, :56],
                       conf[:, :56])
    with pytest.raises(ValueError, match="confidence"):
        jax.eval_shape(model.init, jax.random.key(0), image, normals, depth, conf[..., :1])
    with pytest.raises(ValueError, match="unknown IRM variant"):
        jax.eval_shape(DRN(irm="newton").init, jax.random.key(0), image, normals, depth, conf)


def test_convex_upsampling_with_zero_mask_is_box_mean():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 5, 7, 1)).astype(np.float32)
    up = np.asarray(convex_upsample(jnp.asarray(x), jnp.zeros((2, 5, 7, 144)), 4))
    padded = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    box = sum(padded[:, dy:dy + 5, dx:dx + 7] for dy in range(3) for dx in range(3)) / 9.0
    expected = np.repeat(np.repeat(box, 4, axis=1), 4, axis=2)
    np.testing.assert_allclose(up, expected, atol=1e-6)


def test_convex_upsampling_channel_layout():
    # A mask that puts all weight on neighbour k for sub-pixel (a, b): channel k*16 + a*4 + b.
    x = jnp.arange(12.0).reshape(1, 3, 4, 1)
    mask = np.full((1, 3, 4, 144), -1e4, np.float32)
    for a in range(4):
        for b in range(4):
            k = (a % 3) * 3 + (b % 3)
            mask[..., k * 16 + a * 4 + b] = 0.0
    up = np.asarray(convex_upsample(x, jnp.asarray(mask), 4))[0, ..., 0]
    padded = np.pad(np.arange(12.0).reshape(3, 4), 1)
    for a in range(4):
        for b in range(4):
            dy, dx = a % 3 - 1, b % 3 - 1
            np.testing.assert_allclose(up[1 * 4 + a, 2 * 4 + b], padded[1 + 1 + dy, 2 + 1 + dx])


def test_lowres_inputs_follow_pitfall_8():
    rng = np.random.default_rng(0)
    depth = rng.uniform(size=(1, 32, 48, 1)).astype(np.float32)
    conf = rng.uniform(size=(1, 32, 48, 2)).astype(np.float32)
    c = np.asarray(drn_lib.lowres_triangulation(jnp.asarray(depth), jnp.asarray(conf)))
    np.testing.assert_array_equal(c[..., 0], depth[0, ::4, ::4, 0][None])
    centre = conf.reshape(1, 8, 4, 12, 4, 2)[:, :, 1:3, :, 1:3].mean(axis=(2, 4))
    np.testing.assert_allclose(c[..., 1:], centre, rtol=1e-6)
    torch = pytest.importorskip("torch")
    tf = torch.nn.functional
    t = lambda x: torch.from_numpy(x).permute(0, 3, 1, 2)  # noqa: E731
    ref_d = tf.interpolate(t(depth), scale_factor=0.25, mode="nearest").permute(0, 2, 3, 1).numpy()
    ref_c = tf.interpolate(t(conf), scale_factor=0.25, mode="bilinear",
                           align_corners=False).permute(0, 2, 3, 1).numpy()
    np.testing.assert_array_equal(c[..., :1], ref_d)
    np.testing.assert_allclose(c[..., 1:], ref_c, rtol=1e-6)


# --- parity with a PyTorch build of the reference --------------------------------------------------

@pytest.fixture(scope="module")
def reference():
    pytest.importorskip("torch", reason="parity tests need the torch extra")
    from torch_drn_reference import ReferenceDRN, randomised

    model = randomised(ReferenceDRN())
    return model, drn_lib.from_reference_state_dict(model.state_dict())


def test_encoder_stages_equal_torchvision_resnet18(reference):
    import torch
    from torch_drn_reference import _encode

    from jaxmvd.models.resnet import ResNetPyramid

    model, variables = reference
    image = _inputs(1, (240, 320))[0]
    enc = {c: variables[c]["resnet_rgb"] for c in ("params", "batch_stats")}
    ours = ResNetPyramid().apply(enc, image)
    with torch.no_grad():
        theirs = _encode(model.resnet_rgb, torch.from_numpy(np.array(image)).permute(0, 3, 1, 2))
    assert [o.shape[1:3] for o in ours] == [(60, 80), (30, 40), (15, 20), (8, 10)]
    for o, t in zip(ours, theirs):
        t = t.permute(0, 2, 3, 1).numpy()
        np.testing.assert_allclose(o, t, atol=1e-4 * (1 + np.abs(t).max()))


def test_surrogate_equals_reference_at_240x320(reference):
    import torch

    model, variables = reference
    args = _inputs(1, (240, 320), seed=3)
    k = 3
    out = jax.jit(functools.partial(DRN(irm="surrogate", iterations=k).apply))(variables, *args)
    tt = [torch.from_numpy(np.array(x)).permute(0, 3, 1, 2) for x in args]
    with torch.no_grad():
        depths, log_scales = model(*tt, iterations=k)
    assert len(depths) == out["depth"].shape[0] == k + 1
    for i in range(k + 1):
        for ours, theirs in ((out["depth"][i], depths[i]), (out["log_scale"][i], log_scales[i])):
            theirs = theirs.permute(0, 2, 3, 1).numpy()
            np.testing.assert_allclose(ours, theirs, atol=2e-4 * (1 + np.abs(theirs).max()))


def test_reference_state_dict_import_is_strict(reference):
    model, variables = reference
    sd = {k: v.numpy() for k, v in model.state_dict().items()}
    kernel = variables["params"]["update_block"]["convq"]["Conv_0"]["kernel"]
    assert kernel.shape == (3, 3, 241, 96)
    np.testing.assert_array_equal(kernel, sd["update_block.convq.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(variables["batch_stats"]["resnet_depth"]["layer2_0"]["downsample_bn"]["var"],
                                  sd["resnet_depth.layer2.0.downsample.1.running_var"])
    # A "module." prefix (DataParallel) is accepted.
    drn_lib.from_reference_state_dict({"module." + k: v for k, v in sd.items()})
    missing = dict(sd)
    del missing["feature3_upsampling.2.extended_upsample.4.running_mean"]
    with pytest.raises(KeyError, match="lacks 1 DRN entries"):
        drn_lib.from_reference_state_dict(missing)
    extra = dict(sd, **{"feature_concat.0.weight": np.zeros((1, 1, 1, 1))})
    with pytest.raises(KeyError, match="feature_concat.0.weight"):
        drn_lib.from_reference_state_dict(extra)
    wrong = dict(sd, **{"update_block.convz.weight": np.zeros((96, 243, 3, 3))})
    with pytest.raises(ValueError, match="update_block.convz.weight"):
        drn_lib.from_reference_state_dict(wrong)


# --- IRM variants ---------------------------------------------------------------------------------

def test_grad_inner_gradient_equals_finite_differences():
    rng = np.random.default_rng(0)
    h = rng.normal(size=(1, 6, 7, 8))
    step = IRM_STEPS["grad"](hidden=8, head=8, mask_head=16)
    lowres = jnp.asarray(rng.uniform(0.5, 2.0, (1, 6, 7, 3)), jnp.float32)
    variables = jit_init(step, jax.random.key(1), (jnp.asarray(h, jnp.float32), lowres[..., :1],
                                              jnp.zeros((1, 6, 7, 144))), None, lowres)
    with jax.enable_x64(True):
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64),
                              variables["params"]["depth_decoder"])
        weight = jnp.asarray(rng.uniform(0.1, 1.0, (1, 6, 7, 1)))
        target = jnp.asarray(rng.uniform(0.5, 2.0, (1, 6, 7, 1)))
        valid = jnp.asarray(rng.uniform(size=(1, 6, 7, 1)) > 0.2, jnp.float64)
        cost = lambda y: decoder_cost(params, y, weight, target, valid, head=8)  # noqa: E731
        g = np.asarray(jax.grad(cost)(jnp.asarray(h)))
        eps = 1e-6
        for _ in range(5):
            v = rng.normal(size=h.shape)
            fd = (cost(jnp.asarray(h + eps * v)) - cost(jnp.asarray(h - eps * v))) / (2 * eps)
            np.testing.assert_allclose(np.sum(g * v), fd, rtol=1e-6)


def test_variables_depend_on_neither_the_input_size_nor_k():
    """What init_variables and conftest.jit_init rely on: the canonical init (DRN.for_init; the
    tests' on batch 1 at 64x64) gives the variables an init of the model itself on the real
    inputs would (the variant with the most variables)."""
    model = DRN(config="tiny", irm="grad", iterations=2, depth_scale="median_global", global_log_scale=True)
    args = _inputs(2, (96, 128))
    direct = jax.jit(model.init)(jax.random.key(3), *args)
    jax.tree.map(np.testing.assert_array_equal, direct, jit_init(model, jax.random.key(3), *args))
    # The fields DRN.for_init sets to one value (and grad_fo's own init) change no variable's
    # name, shape or dtype; Flax draws each variable from the key folded with its path, so
    # neither do they change a value.
    def tree(m):
        return jax.tree.map(lambda a: (a.shape, a.dtype), jax.eval_shape(m.init, jax.random.key(3), *args))

    changed = dict(iterations=3, remat=True, unroll=2, solver_steps=9, solver_adjoint="implicit",
                   solver_prox=0.5, solver_rtol=1e-2, solver_atol=1e-3)
    assert set(changed) == set(DRN.VARIABLE_FREE_FIELDS)  # every one of them changed
    for irm in ("solver", *DRN.SAME_VARIABLES_AS):  # the variants those fields (and the mapping) concern
        model = DRN(config="tiny", irm=irm, **changed)
        assert tree(model) == tree(model.for_init()), irm


def test_init_in_parts_gives_the_one_program_init_bitwise():
    """init_variables initialises a DRN as its trunk and its update block (DRN.init_parts), each
    on stand-in inputs: the values of the whole DRN's init in one program on the real inputs
    (grad is checked above, through jit_init)."""
    from jaxmvd.models import init_variables
    from jaxmvd.models.initialize import _UNOPTIMISED

    args = _inputs(2, (64, 96))
    for model in (DRN(config="tiny", irm="surrogate", iterations=2),
                  DRN(config="tiny", irm="solver", iterations=3, depth_scale="median")):
        key = jax.random.key(5)
        whole = jax.jit(model.for_init().init).lower(key, *args).compile(_UNOPTIMISED)(key, *args)
        jax.tree.map(np.testing.assert_array_equal, whole, init_variables(model, key, *args))


def test_solver_lowers_the_cost():
    model = DRN(irm="solver", iterations=3, config="tiny")
    args = _inputs(2, (64, 64))
    # JAX's default generator (the suite's is RBG, tests/conftest.py): the 10 % margin below was
    # set on this initialisation; another one lowers C by 9-11 % a step.
    variables = jit_init(model, jax.random.key(0, impl="threefry2x32"), *args)
    costs = np.asarray(jax.jit(model.apply)(variables, *args)["irm_cost"])  # [K, B, (before, after)]
    assert np.all(np.isfinite(costs))
    assert np.all(costs[..., 1] < 0.9 * costs[..., 0]), costs


def _loss_fn(model, variables):
    def loss(params, args, gt):
        out, _ = model.apply({"params": params, "batch_stats": variables["batch_stats"]}, *args,
                             train=True, mutable=["batch_stats"])
        return refinement_loss(out["depth"], out["log_scale"], gt)[0]
    return loss


@functools.cache
def _degenerate_gradients(irm):
    """Loss and gradients through K = 5 steps for a batch of two degenerate inputs: no
    triangulated depth at all, and a mix of holes, depths clamped to the pickles' 0.1 and huge
    residuals. Same init key for every variant, so "grad" and "grad_fo" share parameters."""
    model = DRN(irm=irm, iterations=5, config="tiny")
    zero = _inputs(1, (64, 64), depth=np.zeros((1, 64, 64, 1), np.float32))
    rng = np.random.default_rng(1)
    mixed_depth = np.where(rng.uniform(size=(1, 64, 64, 1)) < 0.5, 0.0, 0.1).astype(np.float32)
    mixed = _inputs(1, (64, 64), seed=1, depth=mixed_depth)
    mixed = mixed[:3] + (mixed[3] * 1e4,)
    args = tuple(jnp.concatenate([a, b]) for a, b in zip(zero, mixed))
    gt = jnp.asarray(rng.uniform(0.5, 3.0, (2, 64, 64)), jnp.float32)
    variables = jit_init(model, jax.random.key(0), *args)
    return jax.jit(jax.value_and_grad(_loss_fn(model, variables)))(variables["params"], args, gt)


@pytest.mark.parametrize("irm", VARIANTS)
def test_finite_gradients_through_five_steps_at_degenerate_depth(irm):
    loss, grads = _degenerate_gradients(irm)
    assert np.isfinite(loss)
    leaves = jax.tree_util.tree_leaves_with_path(grads)
    bad = [jax.tree_util.keystr(p) for p, g in leaves if not np.all(np.isfinite(g))]
    assert not bad, bad
    if irm != "none":
        kernel = grads["update_block"]["depth_decoder"]["conv1"]["Conv_0"]["kernel"]
        assert np.abs(np.asarray(kernel)).max() > 0


@pytest.mark.parametrize("relative", [False, True])
def test_median_depth_scale_makes_the_network_scale_equivariant(relative):
    """depth_scale="median": scaling the scene (depth and residual, in metres) by c scales the
    refined depth by c at every IRM step; the log-scale shifts by log c (metres) or not at all
    (relative error). Without it, the same network is not equivariant."""
    image, normals, depth, conf = _inputs(2, (64, 64))
    model = DRN(irm="surrogate", iterations=2, config="tiny", depth_scale="median",
                relative_log_scale=relative)
    variables = jit_init(model, jax.random.key(0), image, normals, depth, conf)
    apply = jax.jit(model.apply)
    c = 3.7
    # The residual is in metres, the sqrt Hessian dimensionless.
    scaled_conf = conf * jnp.asarray([c, 1.0]).reshape(1, 1, 1, 2)
    base = apply(variables, image, normals, depth, conf)
    scaled = apply(variables, image, normals, c * depth, scaled_conf)
    np.testing.assert_allclose(scaled["depth"], c * base["depth"], rtol=1e-4, atol=1e-5)
    shift = 0.0 if relative else np.log(c)
    np.testing.assert_allclose(scaled["log_scale"], base["log_scale"] + shift, atol=1e-4)
    metric = DRN(irm="surrogate", iterations=2, config="tiny")
    plain = jax.jit(metric.apply)
    gap = np.abs(plain(variables, image, normals, c * depth, scaled_conf)["depth"]
                 - c * plain(variables, image, normals, depth, conf)["depth"]).max()
    assert gap > 1e-2


def test_median_depth_scale_is_finite_without_any_triangulated_pixel():
    """A keyframe with no triangulated depth (zero parallax) keeps metric units: finite
    outputs and gradients (nanmedian of an empty set is NaN)."""
    image, normals, _, conf = _inputs(1, (64, 64))
    depth = jnp.zeros((1, 64, 64, 1), jnp.float32)
    model = DRN(irm="surrogate", iterations=2, config="tiny", depth_scale="median")
    variables = jit_init(model, jax.random.key(0), image, normals, depth, conf)
    np.testing.assert_array_equal(drn_lib.median_depth_scale(depth), np.ones((1, 1, 1, 1)))

    def loss(params, depth):
        out = model.apply({**variables, "params": params}, image, normals, depth, conf)
        return jnp.sum(out["depth"]) + jnp.sum(out["log_scale"])

    value, (g_params, g_depth) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(variables["params"], depth)
    assert np.isfinite(value)
    assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(g_params))
    assert np.all(np.isfinite(g_depth))
    with pytest.raises(ValueError, match="depth_scale"):
        jit_init(DRN(config="tiny", depth_scale="mean"), jax.random.key(0), image, normals, depth, conf)


_MEDIAN_GLOBAL = DRN(irm="surrogate", iterations=2, config="tiny", depth_scale="median_global",
                     global_log_scale=True)


def test_median_global_depth_scale_learns_one_scale_per_keyframe():
    """depth_scale="median_global" starts as "median" (zero-initialised correction), then a
    change of its head's last layer rescales each keyframe's depth map as a whole: every IRM
    step, every pixel by the same factor exp(log_correction), bounded, and the head gets a
    gradient. Finite without any triangulated pixel too."""
    image, normals, depth, conf = _inputs(2, (64, 64))
    model = _MEDIAN_GLOBAL  # with its global log-scale too (zero at init: the same outputs)
    variables = jit_init(model, jax.random.key(0), image, normals, depth, conf)
    apply = jax.jit(model.apply)
    base = apply(variables, image, normals, depth, conf)
    median = DRN(irm="surrogate", iterations=2, config="tiny", depth_scale="median")
    params = {k: v for k, v in variables["params"].items() if k != "global_scale"}
    plain = jax.jit(median.apply)({**variables, "params": params}, image, normals, depth, conf)
    # two compilations: equal up to float32 round-off (1e-9 m on depths near 0)
    np.testing.assert_allclose(base["depth"], plain["depth"], rtol=1e-6, atol=1e-8)
    np.testing.assert_array_equal(base["log_correction"], np.zeros(2))

    head = variables["params"]["global_scale"]
    pushed = jax.tree_util.tree_map(lambda x: x, variables)
    pushed["params"]["global_scale"] = {**head, "dense2": {**head["dense2"], "bias": jnp.asarray([0.4, 0.0])}}
    out = apply(pushed, image, normals, depth, conf)
    c = np.exp(np.asarray(out["log_correction"]))
    assert np.all(c > 1.3) and np.all(c < np.exp(drn_lib.MAX_LOG_CORRECTION))
    np.testing.assert_allclose(out["depth"], base["depth"] * c.reshape(1, 2, 1, 1, 1), rtol=1e-5)
    np.testing.assert_allclose(out["log_scale"], base["log_scale"] + np.log(c).reshape(1, 2, 1, 1, 1),
                               atol=1e-5)
    huge = jax.tree_util.tree_map(lambda x: x, variables)
    huge["params"]["global_scale"] = {**head, "dense2": {**head["dense2"], "bias": jnp.asarray([1e6, 0.0])}}
    np.testing.assert_allclose(apply(huge, image, normals, depth, conf)["log_correction"],
                               drn_lib.MAX_LOG_CORRECTION, rtol=1e-6)

    def loss(params, depth):
        out = model.apply({**variables, "params": params}, image, normals, depth, conf)
        return jnp.mean(jnp.abs(out["depth"] - 2.0)) + jnp.mean(out["log_scale"])

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))
    grads, _ = grad(variables["params"], depth)
    assert np.abs(np.asarray(grads["global_scale"]["dense2"]["kernel"])).max() > 0
    g_params, g_depth = grad(variables["params"], jnp.zeros_like(depth))
    assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(g_params))
    assert np.all(np.isfinite(g_depth))


def test_global_log_scale_offsets_every_pixel_of_a_keyframe():
    """global_log_scale: the global head's second output shifts every pixel's log-scale of its
    keyframe, at every IRM step, and leaves the depths alone; it needs median_global."""
    image, normals, depth, conf = _inputs(2, (64, 64))
    model = _MEDIAN_GLOBAL  # the model of the test above: its init and compiled apply again
    variables = jit_init(model, jax.random.key(0), image, normals, depth, conf)
    apply = jax.jit(model.apply)
    base = apply(variables, image, normals, depth, conf)
    head = variables["params"]["global_scale"]
    shifted = jax.tree_util.tree_map(lambda x: x, variables)
    bias = jnp.asarray([0.0, 0.5])
    shifted["params"]["global_scale"] = {**head, "dense2": {**head["dense2"], "bias": bias}}
    out = apply(shifted, image, normals, depth, conf)
    offset = drn_lib.MAX_LOG_CORRECTION * np.tanh(0.5 / drn_lib.MAX_LOG_CORRECTION)
    np.testing.assert_allclose(out["depth"], base["depth"], rtol=1e-6)
    np.testing.assert_allclose(out["log_scale"], base["log_scale"] + offset, atol=1e-5)
    with pytest.raises(ValueError, match="global_log_scale"):
        DRN(config="tiny", depth_scale="median", global_log_scale=True).init(
            jax.random.key(0), image, normals, depth, conf)


def test_grad_fo_stops_the_second_order_term():
    # Same forward pass and loss as "grad"; the gradients differ only through the inner
    # gradient's dependence on the depth decoder's parameters.
    (loss2, g2), (loss1, g1) = _degenerate_gradients("grad"), _degenerate_gradients("grad_fo")
    np.testing.assert_allclose(loss1, loss2, rtol=1e-6)
    k2 = g2["update_block"]["depth_decoder"]["conv1"]["Conv_0"]["kernel"]
    k1 = g1["update_block"]["depth_decoder"]["conv1"]["Conv_0"]["kernel"]
    assert not np.allclose(k1, k2, rtol=1e-3, atol=0)


@pytest.mark.parametrize("irm", ["surrogate", "grad", "solver"])
def test_jit_equals_no_jit(irm):
    model = DRN(irm=irm, iterations=2, config="tiny")
    args = _inputs(1, (32, 48))
    variables = jit_init(model, jax.random.key(0), *args)
    eager = model.apply(variables, *args)
    jitted = jax.jit(model.apply)(variables, *args)
    for key in ("depth", "log_scale", "irm_cost"):
        np.testing.assert_allclose(eager[key], jitted[key], rtol=1e-4, atol=1e-5)


def test_remat_and_rolled_scan_give_the_same_gradients():
    args = _inputs(1, (32, 32))
    gt = jnp.asarray(np.random.default_rng(0).uniform(0.5, 3.0, (1, 32, 32)), jnp.float32)
    grads = []
    for remat, unroll in ((False, None), (True, None)):  # unrolled without, rolled with remat
        model = DRN(irm="surrogate", iterations=2, config="tiny", remat=remat, unroll=unroll)
        variables = jit_init(model, jax.random.key(0), *args)
        grads.append(jax.jit(jax.grad(_loss_fn(model, variables)))(variables["params"], args, gt))
    # Conv biases in front of BN have a zero true gradient (float noise ~1e-9): the tolerance
    # is relative to the largest gradient of all, not per leaf.
    scale = max(float(np.abs(a).max()) for a in jax.tree_util.tree_leaves(grads[0]))
    for a, b in zip(jax.tree_util.tree_leaves(grads[0]), jax.tree_util.tree_leaves(grads[1])):
        # (1e-4 of the scale: compiled without XLA's optimisation passes, tests/conftest.py,
        # those zero gradients come out as noise up to 8e-5 of it.)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * scale)


# --- loss -----------------------------------------------------------------------------------------

def test_refinement_loss_hand_computed():
    np.testing.assert_allclose(iteration_weights(6), [1.2 ** -(5 - k) for k in range(6)], rtol=1e-6)
    gt = np.zeros((2, 4, 4), np.float32)
    gt[0, 0, 0], gt[1, 2, 3] = 2.0, 1.0
    depths = np.ones((2, 2, 4, 4, 1), np.float32)
    log_scales = np.zeros((2, 2, 4, 4, 1), np.float32)
    log_scales[1] = np.log(2.0)
    total, per_iter = refinement_loss(jnp.asarray(depths), jnp.asarray(log_scales), jnp.asarray(gt))
    # Valid pixels: |1-2| e^0 + 0 = 1 and |1-1| = 0 -> L_0 = 1/16; with u = log 2: (0.5 + 2 log 2)/16.
    l1 = (0.5 + 2 * np.log(2.0)) / 16
    np.testing.assert_allclose(per_iter, [1 / 16, l1], rtol=1e-6)
    np.testing.assert_allclose(total, 1 / 16 / 1.2 + l1, rtol=1e-6)
    total_l1, _ = refinement_loss(jnp.asarray(depths), jnp.asarray(log_scales), jnp.asarray(gt), kind="l1")
    np.testing.assert_allclose(total_l1, 1 / 16 / 1.2 + 1 / 16, rtol=1e-6)


def test_train_step_lowers_the_loss_without_a_host_transfer():
    """The training step (the one `fit` runs) lowers the loss, and runs with every transfer
    between host and device disallowed once its inputs are placed: no host round trip inside
    it, so it runs unchanged on any backend."""
    from jaxmvd.train import create_train_state, drn_optimizer, make_drn_train_step

    model = DRN(irm="surrogate", iterations=2, config="tiny")
    image, normals, depth, conf = _inputs(2, (32, 32))
    gt = jnp.where(depth[..., 0] > 0, depth[..., 0] * 1.1, 1.5)
    device = jax.devices()[0]
    batch = jax.device_put({"image": image, "normals": normals, "tri_depth": depth, "confidence": conf,
                            "gt_depth": gt}, device)
    optimizer = drn_optimizer(1e-3)
    state = create_train_state(jit_init(model, jax.random.key(0), image, normals, depth, conf), optimizer)
    state = jax.device_put(state, device)
    step = make_drn_train_step(model, optimizer)
    history = []
    with jax.transfer_guard("disallow"):
        for _ in range(8):
            state, metrics = step(state, batch)
            history.append(metrics["loss"])
    losses = [float(x) for x in history]
    assert metrics["loss_per_iteration"].shape == (3,)
    assert int(state.step) == 8 and np.all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses


def test_keyframe_scale_loss_supervises_the_median_global_correction():
    """keyframe_scale_loss = sum_b |log S_b - log median(gt_b)| over pixels with GT and a
    triangulated depth; a keyframe with none adds 0 (finite gradient). Trained with it, the
    median_global head's correction moves towards the keyframes' true scale error."""
    gt = np.zeros((3, 4, 4), np.float32)
    tri = np.zeros((3, 4, 4, 1), np.float32)
    gt[0, 0, :3], tri[0, 0, :3] = (1.0, 2.0, 4.0), 1.0  # median 2 on the scored pixels
    gt[0, 1, 0] = 100.0  # GT without a triangulated depth: not scored
    gt[1, 2, 2], tri[1, 2, 2] = 3.0, 1.0
    tri[2, 0, 0] = 1.0  # no GT at all: contributes 0
    log_s = jnp.asarray([0.0, np.log(3.0) + 0.5, 7.0])
    np.testing.assert_allclose(keyframe_scale_loss(log_s, jnp.asarray(tri), jnp.asarray(gt)),
                               np.log(2.0) + 0.5, rtol=1e-6)
    g = jax.grad(keyframe_scale_loss)(log_s, jnp.asarray(tri), jnp.asarray(gt))
    np.testing.assert_allclose(g, [-1.0, 1.0, 0.0])

    from jaxmvd.train import create_train_state, drn_optimizer, make_drn_train_step

    image, normals, depth, conf = _inputs(2, (32, 32))
    gt2 = jnp.where(depth[..., 0] > 0, depth[..., 0] * 1.5, 0.0)  # every keyframe 1.5x too shallow
    batch = {"image": image, "normals": normals, "tri_depth": depth, "confidence": conf, "gt_depth": gt2}
    model = DRN(irm="surrogate", iterations=1, config="tiny", depth_scale="median_global")
    with pytest.raises(ValueError, match="median_global"):
        make_drn_train_step(DRN(irm="surrogate", iterations=1, config="tiny"), drn_optimizer(),
                            scale_weight=1.0)
    optimizer = drn_optimizer(3e-3)
    state = create_train_state(jit_init(model, jax.random.key(0), image, normals, depth, conf), optimizer)
    step = make_drn_train_step(model, optimizer, scale_weight=1.0)
    first = None
    for _ in range(10):
        state, metrics = step(state, batch)
        first = float(metrics["scale_loss"]) if first is None else first
    assert np.isfinite(float(metrics["loss"])) and float(metrics["scale_loss"]) < 0.7 * first
    c = jax.jit(model.apply)({"params": state.params, "batch_stats": state.batch_stats}, image, normals,
                             depth, conf)["log_correction"]
    assert np.all(np.asarray(c) > 0.1), c  # towards log 1.5 = 0.41


def test_decoupled_laplace_loss_keeps_the_uncertainty_off_the_depth():
    rng = np.random.default_rng(0)
    depths = jnp.asarray(rng.uniform(0.5, 3, (2, 1, 4, 4, 1)), jnp.float32)
    gt = jnp.asarray(rng.uniform(0.5, 3, (1, 4, 4)), jnp.float32).at[0, 0, 0].set(0.0)
    for u_value in (-2.0, 0.0, 3.0):
        u = jnp.full(depths.shape, u_value)
        loss = lambda d, u: refinement_loss(d, u, gt, kind="laplace_decoupled")[0]  # noqa: E731
        plain = lambda d, u=u: refinement_loss(d, u, gt, kind="l1")[0]  # noqa: E731
        # The depth's gradient is the plain L1 one, whatever u is ...
        np.testing.assert_allclose(jax.grad(loss)(depths, u), jax.grad(plain)(depths), rtol=1e-6)
        # ... and u's gradient is the Laplace likelihood's.
        laplace = lambda u: refinement_loss(depths, u, gt, kind="laplace")[0]  # noqa: E731
        np.testing.assert_allclose(jax.grad(loss, argnums=1)(depths, u), jax.grad(laplace)(u), rtol=1e-6)
