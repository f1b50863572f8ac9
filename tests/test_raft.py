"""RAFT: parity with torchvision on random weights, weight import, losses, train steps."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_init

from jaxmvd.data import SyntheticSequence, build_sample
from jaxmvd.models import RAFT
from jaxmvd.models import raft as raft_lib
from jaxmvd.models.correlation import correlation_pyramid, lookup, pad_pyramid

torch = pytest.importorskip("torch", reason="parity tests need the torch extra")
tv_raft = pytest.importorskip("torchvision.models.optical_flow.raft")


def _torch_model(variant):
    torch.manual_seed(0)
    model = (tv_raft.raft_large if variant == "large" else tv_raft.raft_small)(weights=None).eval()
    with torch.no_grad():  # non-trivial BN statistics, so that eval-mode BN is exercised
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return model


@functools.cache
def _pair(h=240, w=320):
    seq = SyntheticSequence(num_frames=4, size=(h, w), seed=1)
    sample = build_sample(seq, 0, [2], (h, w))
    return sample["images"][:1], sample["images"][1:2]


def _to_torch(images):
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2) / 127.5 - 1.0


@pytest.fixture(scope="module", params=["large", "small"])
def converted(request):
    model = _torch_model(request.param)
    return request.param, model, raft_lib.from_torch_state_dict(model.state_dict(), request.param)


def test_parameter_counts():
    for variant, expected in (("large", 5_257_536), ("small", 990_162)):
        v = jax.eval_shape(functools.partial(RAFT(variant).init, iters=1), jax.random.key(0),
                           jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 64, 64, 3)))
        assert sum(x.size for x in jax.tree_util.tree_leaves(v["params"])) == expected


def test_feature_and_context_maps(converted):
    variant, model, variables = converted
    cfg = raft_lib.CONFIGS[variant]
    im1, _ = _pair()
    x = 2 * (im1 / 255.0) - 1
    with torch.no_grad():
        ref_f = model.feature_encoder(_to_torch(im1)).permute(0, 2, 3, 1).numpy()
        ref_c = model.context_encoder(_to_torch(im1)).permute(0, 2, 3, 1).numpy()
    enc_f = raft_lib.Encoder(cfg.feature_layers, "instance", cfg.block)
    enc_c = raft_lib.Encoder(cfg.context_layers, cfg.context_norm, cfg.block)
    ctx_vars = {"params": variables["params"]["context_encoder"]}
    if "batch_stats" in variables:
        ctx_vars["batch_stats"] = variables["batch_stats"]["context_encoder"]
    ours_f = enc_f.apply({"params": variables["params"]["feature_encoder"]}, x, False)
    ours_c = enc_c.apply(ctx_vars, x, False)
    np.testing.assert_allclose(ours_f, ref_f, atol=1e-4 * (1 + np.abs(ref_f).max()))
    np.testing.assert_allclose(ours_c, ref_c, atol=1e-4 * (1 + np.abs(ref_c).max()))


@pytest.mark.parametrize("radius", [3, 4])
def test_correlation_lookup_matches_torchvision(radius):
    rng = np.random.default_rng(0)
    f1, f2 = (rng.normal(size=(2, 30, 40, 32)).astype(np.float32) for _ in range(2))
    # Centres inside, on the border, far outside and at fractional positions.
    coords = np.stack(np.meshgrid(np.arange(40.0), np.arange(30.0), indexing="xy"), -1)[None]
    coords = np.repeat(coords, 2, 0) + rng.uniform(-12, 12, (2, 30, 40, 2)).astype(np.float32)
    coords[0, 0, 0] = (-40.0, 3.0)
    coords[1, 2, 3] = (39.0, 29.0)
    coords[1, 5, 5] = (200.0, -300.0)
    block = tv_raft.CorrBlock(num_levels=4, radius=radius)
    block.build_pyramid(torch.from_numpy(f1).permute(0, 3, 1, 2), torch.from_numpy(f2).permute(0, 3, 1, 2))
    ref = block.index_pyramid(torch.from_numpy(coords.astype(np.float32)).permute(0, 3, 1, 2))
    ref = ref.permute(0, 2, 3, 1).numpy()
    ours = lookup(pad_pyramid(correlation_pyramid(jnp.asarray(f1), jnp.asarray(f2)), radius),
                  jnp.asarray(coords, jnp.float32), radius)
    np.testing.assert_allclose(ours, ref, atol=1e-4)


@pytest.mark.parametrize("iters", [1, 12])
def test_flow_matches_torchvision(converted, iters):
    variant, model, variables = converted
    im1, im2 = _pair()
    with torch.no_grad():
        ref = model(_to_torch(im1), _to_torch(im2), num_flow_updates=iters)[-1].permute(0, 2, 3, 1).numpy()
    ours = jax.jit(lambda v, a, b: RAFT(variant).apply(v, a, b, iters=iters))(variables, im1, im2)
    assert np.abs(ours - ref).max() <= 1e-3 * (1 + np.abs(ref).max())


def _torchvision_to_princeton(sd, variant):
    """Inverse renaming, written independently of the importer: torchvision -> princeton-vl."""
    out = {}
    last_norm = 3 if variant == "large" else 4
    for key, value in sd.items():
        p = key.split(".")
        if p[0] in ("feature_encoder", "context_encoder"):
            net = {"feature_encoder": "fnet", "context_encoder": "cnet"}[p[0]]
            if p[1] == "convnormrelu":
                name = {"0": "conv1", "1": "norm1"}[p[2]]
                new = [net, name, *p[3:]]
            elif p[1] == "conv":
                new = [net, "conv2", *p[2:]]
            elif p[3] == "downsample":
                new = [net, p[1], p[2], "downsample", *p[4:]]
                if p[4] == "1":  # princeton keeps the shortcut norm under two names
                    out[".".join([net, p[1], p[2], f"norm{last_norm}", *p[5:]])] = value
            else:
                idx = p[3].removeprefix("convnormrelu")
                new = [net, p[1], p[2], ("conv" if p[4] == "0" else "norm") + idx, *p[5:]]
        elif p[0] == "update_block":
            if p[1] == "motion_encoder":
                name = {"convcorr1": "convc1", "convcorr2": "convc2", "convflow1": "convf1",
                        "convflow2": "convf2", "conv": "conv"}[p[2]]
                new = ["update_block", "encoder", name, *p[4:]]
            elif p[1] == "recurrent_block":
                suffix = p[2].removeprefix("convgru") if variant == "large" else ""
                new = ["update_block", "gru", p[3] + suffix, *p[4:]]
            else:
                new = p
        elif p[0] == "mask_predictor":
            new = ["update_block", "mask", "0" if p[1] == "convrelu" else "2", p[-1]]
        out["module." + ".".join(new)] = value
    return out


def test_princeton_names_round_trip(converted):
    variant, model, variables = converted
    princeton = _torchvision_to_princeton(model.state_dict(), variant)
    if variant == "large":  # only raft_large has norm parameters (cnet BatchNorm)
        assert any(".norm3." in k for k in princeton)
    again = raft_lib.from_torch_state_dict(princeton, variant)
    jax.tree_util.tree_map(np.testing.assert_array_equal, again, variables)
    stripped = {k.removeprefix("module."): v for k, v in princeton.items()}
    jax.tree_util.tree_map(np.testing.assert_array_equal,
                           raft_lib.from_torch_state_dict(stripped, variant), variables)


def test_import_is_strict(converted):
    variant, model, _ = converted
    sd = dict(model.state_dict())
    key = next(k for k in sd if "flow_head.conv2.weight" in k)
    missing = {k: v for k, v in sd.items() if k != key}
    with pytest.raises(KeyError, match="lacks"):
        raft_lib.from_torch_state_dict(missing, variant)
    with pytest.raises(KeyError, match="bogus"):
        raft_lib.from_torch_state_dict({**sd, "update_block.bogus.weight": sd[key]}, variant)


def test_pth_to_orbax_round_trip(tmp_path, converted):
    variant, model, variables = converted
    torch.save(model.state_dict(), tmp_path / "raft.pth")
    out = raft_lib.convert_pth_to_orbax(tmp_path / "raft.pth", tmp_path / "ckpt", variant)
    restored = raft_lib.load_orbax_variables(out, variant)
    jax.tree_util.tree_map(np.testing.assert_array_equal, restored, variables)


def test_flip_tta_runs_three_passes():
    model = RAFT("small")
    im1, im2 = _pair(64, 96)
    variables = jit_init(model, jax.random.key(0), im1, im2, iters=1)
    plain = jax.jit(functools.partial(model.apply, iters=2))(variables, im1, im2)
    tta = jax.jit(functools.partial(raft_lib.flip_tta_flow, model, iters=2))(variables, im1, im2)
    assert tta.shape == plain.shape and bool(jnp.isfinite(tta).all())
    assert not np.allclose(tta, plain)


def test_variables_depend_on_neither_the_input_size_nor_iters():
    """What conftest.jit_init relies on for RAFT (it initialises on batch 1 at 64x64)."""
    model = RAFT("small")
    x = jnp.asarray(np.random.default_rng(0).uniform(0, 255, (2, 96, 128, 3)), jnp.float32)
    direct = jax.jit(lambda key: model.init(key, x, x, iters=2))(jax.random.key(3))
    jax.tree.map(np.testing.assert_array_equal, direct, jit_init(model, jax.random.key(3), x, x, iters=1))
