"""RAFT optical flow (Teed & Deng, ECCV 2020) in Flax, layer-exact with torchvision's
`raft_large` / `raft_small` and princeton-vl/RAFT (REFERENCE §2.2).

NHWC; images in [0, 255], mapped to [-1, 1] inside. The iterations are one `nn.scan` over
`UpdateBlock`; coordinates are detached at the start of every step, as the original.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxmvd.models import layers
from jaxmvd.models.correlation import correlation_pyramid, lookup, pad_pyramid
from jaxmvd.models.layers import (
    ConvWeights,
    convex_upsample,
    instance_norm,
    norm_partial,
    resize_align_corners,
)
from jaxmvd.models.weights import import_state_dict

# RAFT's convolutions take their kernel gradient per tap at low resolution: XLA:CPU's own is
# 40x slower than the forward pass in the scanned update block (layers.TAP_GRAD_MAX_PIXELS).
Conv = functools.partial(layers.Conv, tap_grad=True)
conv2d = functools.partial(layers.conv2d, tap_grad=True)


@dataclass(frozen=True)
class RAFTConfig:
    block: str  # "residual" | "bottleneck"
    feature_layers: tuple[int, ...]
    context_layers: tuple[int, ...]
    context_norm: str  # "batch" | "none"
    radius: int
    corr_layers: tuple[int, ...]
    flow_layers: tuple[int, int]
    motion_out: int
    hidden: int
    gru_kernels: tuple[tuple[int, int], ...]
    head_hidden: int
    convex_mask: bool


CONFIGS = {
    "large": RAFTConfig("residual", (64, 64, 96, 128, 256), (64, 64, 96, 128, 256), "batch", 4,
                        (256, 192), (128, 64), 128, 128, ((1, 5), (5, 1)), 256, True),
    "small": RAFTConfig("bottleneck", (32, 32, 64, 96, 128), (32, 32, 64, 96, 160), "none", 3,
                        (96,), (64, 32), 82, 96, ((3, 3),), 128, False),
}
NUM_LEVELS = 4


class Norm(nn.Module):
    """'instance' (no affine, no statistics), 'batch' (PyTorch eps/momentum) or 'none'."""

    kind: str
    batch_norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, x, train: bool):
        if self.kind == "instance":
            return instance_norm(x)
        if self.kind == "batch":
            return self.batch_norm()(x, use_running_average=not train)
        return x


def _shortcut(block: nn.Module, x, train: bool):
    """Identity, or (for a strided block) 1x1 strided conv + norm, named as the original."""
    if block.stride == 1:
        return x
    x = Conv(block.features, 1, block.stride, name="downsample_conv")(x)
    return Norm(block.norm, block.batch_norm, name="downsample_norm")(x, train)


class ResidualBlock(nn.Module):
    features: int
    norm: str
    stride: int = 1
    batch_norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, x, train: bool):
        y = Conv(self.features, 3, self.stride, name="conv1")(x)
        norm = functools.partial(Norm, self.norm, self.batch_norm)
        y = nn.relu(norm(name="norm1")(y, train))
        y = nn.relu(norm(name="norm2")(Conv(self.features, 3, name="conv2")(y), train))
        return nn.relu(_shortcut(self, x, train) + y)


class BottleneckBlock(nn.Module):
    features: int
    norm: str
    stride: int = 1
    batch_norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, x, train: bool):
        mid = self.features // 4
        norm = functools.partial(Norm, self.norm, self.batch_norm)
        y = nn.relu(norm(name="norm1")(Conv(mid, 1, name="conv1")(x), train))
        y = nn.relu(norm(name="norm2")(Conv(mid, 3, self.stride, name="conv2")(y), train))
        y = nn.relu(norm(name="norm3")(Conv(self.features, 1, name="conv3")(y), train))
        return nn.relu(_shortcut(self, x, train) + y)


class Encoder(nn.Module):
    """7x7/2 stem, three stages of two blocks (strides 1, 2, 2), 1x1 output conv: H/8."""

    layers: tuple[int, ...]
    norm: str
    block: str
    batch_norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, x, train: bool):
        block = ResidualBlock if self.block == "residual" else BottleneckBlock
        stem = Conv(self.layers[0], 7, 2, name="stem_conv")(x)
        x = nn.relu(Norm(self.norm, self.batch_norm, name="stem_norm")(stem, train))
        for stage, (features, stride) in enumerate(zip(self.layers[1:4], (1, 2, 2)), 1):
            x = block(features, self.norm, stride, self.batch_norm, name=f"layer{stage}_0")(x, train)
            x = block(features, self.norm, 1, self.batch_norm, name=f"layer{stage}_1")(x, train)
        return Conv(self.layers[4], 1, name="out_conv")(x)


class ConvGRU(nn.Module):
    """The original's ConvGRU on x = [context, motion], with the context's share of each gate
    computed once per flow estimate (`context_terms`) instead of once per iteration.

    A convolution is linear in its input channels, so conv([h, ctx, m]) = conv_h(h) +
    conv_ctx(ctx) + conv_m(m): the kernels are the original's [h, context, motion] ones,
    sliced (the state-dict layout is unchanged)."""

    hidden: int
    kernel: tuple[int, int]
    context: int
    motion: int

    def setup(self):
        fan = self.hidden + self.context + self.motion
        self.convz = ConvWeights(self.hidden, self.kernel, fan)
        self.convr = ConvWeights(self.hidden, self.kernel, fan)
        self.convq = ConvWeights(self.hidden, self.kernel, fan)

    def context_terms(self, context):
        """Loop-invariant parts: the context's share of each gate (with its bias), and the
        kernels regrouped by input, [h -> z, r], [motion -> z, r, q] and [r * h -> q], so that
        each iteration runs three convolutions on its own inputs and no concatenation."""
        h, c = self.hidden, self.context
        (kz, bz), (kr, br), (kq, bq) = self.convz(), self.convr(), self.convq()
        hidden_zr = jnp.concatenate([kz[:, :, :h], kr[:, :, :h]], axis=3)
        motion_zrq = jnp.concatenate([k[:, :, h + c:] for k in (kz, kr, kq)], axis=3)
        context_zrq = conv2d(context, jnp.concatenate([k[:, :, h:h + c] for k in (kz, kr, kq)], axis=3),
                             jnp.concatenate([bz, br, bq]))
        return hidden_zr, motion_zrq, kq[:, :, :h], context_zrq

    def __call__(self, h, motion, terms):
        hidden_zr, motion_zrq, hidden_q, context_zrq = terms
        n = self.hidden
        from_x = conv2d(motion, motion_zrq) + context_zrq  # the x = [context, motion] share
        zr = conv2d(h, hidden_zr) + from_x[..., : 2 * n]
        z, r = nn.sigmoid(zr[..., :n]), nn.sigmoid(zr[..., n:])
        q = jnp.tanh(conv2d(r * h, hidden_q) + from_x[..., 2 * n:])
        return (1 - z) * h + z * q


class MotionEncoder(nn.Module):
    corr_layers: tuple[int, ...]
    flow_layers: tuple[int, int]
    out: int

    @nn.compact
    def __call__(self, flow, corr):
        c = nn.relu(Conv(self.corr_layers[0], 1, name="convcorr1")(corr))
        if len(self.corr_layers) > 1:
            c = nn.relu(Conv(self.corr_layers[1], 3, name="convcorr2")(c))
        f = nn.relu(Conv(self.flow_layers[0], 7, name="convflow1")(flow))
        f = nn.relu(Conv(self.flow_layers[1], 3, name="convflow2")(f))
        out = nn.relu(Conv(self.out - 2, 3, name="conv")(jnp.concatenate([c, f], axis=-1)))
        return jnp.concatenate([out, flow], axis=-1)


def convex_upsample_flow(flow, mask, factor: int = 8):
    """RAFT's convex upsampling of factor * flow ([B, h, w, 2] -> [B, 8h, 8w, 2])."""
    return convex_upsample(factor * flow, mask, factor)


def bilinear_upsample_flow(flow, factor: int = 8):
    """factor * bilinear upsampling with align_corners=True (raft_small's upsampling)."""
    b, h, w, _ = flow.shape
    return factor * resize_align_corners(flow, (h * factor, w * factor))


class UpdateBlock(nn.Module):
    """Motion encoder, ConvGRU(s) and flow head. `context_terms` runs once per flow estimate;
    `__call__` is one refinement iteration, scanned over with the parameters shared. With
    `collect`, it emits (hidden, flow) of every iteration for upsampling; inference upsamples
    only the last."""

    config: RAFTConfig
    collect: bool = False

    def setup(self):
        cfg = self.config
        self.motion_encoder = MotionEncoder(cfg.corr_layers, cfg.flow_layers, cfg.motion_out)
        context = cfg.context_layers[-1] - cfg.hidden  # the context encoder's rest after h0
        self.grus = tuple(ConvGRU(cfg.hidden, k, context, cfg.motion_out) for k in cfg.gru_kernels)
        self.flow_head_conv1 = Conv(cfg.head_hidden, 3)
        self.flow_head_conv2 = Conv(2, 3)

    def context_terms(self, context):
        return tuple(gru.context_terms(context) for gru in self.grus)

    def __call__(self, carry, _, terms, pyramid, coords0):
        cfg = self.config
        hidden, coords1 = carry
        # The original detaches the coordinates at the start of every iteration: each update
        # is trained as a residual on a fixed estimate.
        coords1 = jax.lax.stop_gradient(coords1)
        corr = lookup(pyramid, coords1, cfg.radius)
        flow = coords1 - coords0
        motion = self.motion_encoder(flow, corr)
        for gru, gru_terms in zip(self.grus, terms):
            hidden = gru(hidden, motion, gru_terms)
        delta = self.flow_head_conv2(nn.relu(self.flow_head_conv1(hidden)))
        coords1 = coords1 + delta
        return (hidden, coords1), ((hidden, coords1 - coords0) if self.collect else None)


class Upsampler(nn.Module):
    """x8 upsampling of low-resolution flow: convex with a mask predicted from the hidden state
    (large; mask x 0.25 as the original) or bilinear with align_corners=True (small)."""

    convex: bool

    @nn.compact
    def __call__(self, hidden, flow):
        if not self.convex:
            return bilinear_upsample_flow(flow)
        mask = nn.relu(Conv(256, 3, name="mask_conv1")(hidden))
        mask = 0.25 * Conv(576, 1, name="mask_conv2")(mask)
        return convex_upsample_flow(flow, mask)


class RAFT(nn.Module):
    """RAFT flow from image1 to image2 ([B, H, W, 3] in [0, 255], H and W divisible by 8).

    `train=False` returns the final flow [B, H, W, 2]; `train=True` returns every iteration's
    upsampled flow [iters, B, H, W, 2] (and batch statistics update: mutable=["batch_stats"]).

    One keyframe to many views (inference): image1 [1, H, W, 3] with image2 [V, H, W, 3] encodes
    the keyframe's features and context once and shares them by all V flows (the same flows as
    V pairs: the feature encoder normalises per image, the context encoder uses running BN
    statistics in inference).
    """

    variant: str = "large"
    axis_name: str | None = None  # pmap axis for synchronised batch statistics (context encoder)

    @nn.compact
    def __call__(self, image1, image2, iters: int = 12, train: bool = False, flow_init=None):
        cfg = CONFIGS[self.variant]
        batch_norm = norm_partial(self.axis_name)
        b1, height, width, _ = image1.shape
        b = image2.shape[0]
        if height % 8 or width % 8:
            raise ValueError(f"RAFT needs H and W divisible by 8, got {height}x{width}")
        shared = b1 == 1 and b > 1  # one keyframe, many views
        if b1 != b and not shared:
            raise ValueError(f"RAFT pairs need equal batches (or one keyframe), got {b1} and {b}")
        if shared and train:
            raise ValueError("one keyframe to many views is for inference (train=False): in "
                             "training the context encoder's batch statistics need every pair")
        image1 = 2 * (image1 / 255.0) - 1.0
        image2 = 2 * (image2 / 255.0) - 1.0
        fmaps = Encoder(cfg.feature_layers, "instance", cfg.block, name="feature_encoder")(
            jnp.concatenate([image1, image2], axis=0), train)
        fmap1, fmap2 = fmaps[:b1], fmaps[b1:]
        fmap1 = jnp.broadcast_to(fmap1, fmap2.shape)
        pyramid = pad_pyramid(correlation_pyramid(fmap1, fmap2, NUM_LEVELS), cfg.radius)
        ctx = Encoder(cfg.context_layers, cfg.context_norm, cfg.block, batch_norm,
                      name="context_encoder")(image1, train)
        ctx = jnp.broadcast_to(ctx, (b,) + ctx.shape[1:])
        hidden = jnp.tanh(ctx[..., : cfg.hidden])
        context = nn.relu(ctx[..., cfg.hidden:])
        h8, w8 = height // 8, width // 8
        grid = jnp.stack(jnp.meshgrid(jnp.arange(w8, dtype=jnp.float32),
                                      jnp.arange(h8, dtype=jnp.float32), indexing="xy"), axis=-1)
        coords0 = jnp.broadcast_to(grid, (b, h8, w8, 2))
        coords1 = coords0 if flow_init is None else coords0 + flow_init
        update = UpdateBlock(cfg, collect=train, name="update")
        terms = update.context_terms(context)
        scan = nn.scan(
            lambda block, carry, x, *static: block(carry, x, *static),
            variable_broadcast="params", split_rngs={"params": False},
            in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast), length=iters,
        )
        (hidden, coords1), collected = scan(update, (hidden, coords1), None, terms, pyramid, coords0)
        upsample = Upsampler(cfg.convex_mask, name="upsampler")
        if not train:
            # The original upsamples after every iteration; only the last one is returned, so
            # inference upsamples once (same output, no mask head per iteration).
            return upsample(hidden, coords1 - coords0)
        hiddens, flows = collected  # [iters, B, h, w, .]
        merge = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
        up = upsample(merge(hiddens), merge(flows))
        return up.reshape((iters, b) + up.shape[1:])


def raft_large() -> RAFT:
    return RAFT("large")


def raft_small() -> RAFT:
    return RAFT("small")


def flip_tta_flow(model: RAFT, variables, image1, image2, iters: int = 12):
    """Flip test-time augmentation (REFERENCE §2.2): the mean of the plain flow, the flow of the
    vertically flipped pair (flipped back, dy negated) and of the horizontally flipped pair
    (flipped back, dx negated)."""
    plain = model.apply(variables, image1, image2, iters=iters)
    vflip = model.apply(variables, image1[:, ::-1], image2[:, ::-1], iters=iters)[:, ::-1]
    hflip = model.apply(variables, image1[:, :, ::-1], image2[:, :, ::-1], iters=iters)[:, :, ::-1]
    vflip = vflip * jnp.array([1.0, -1.0]).reshape(1, 1, 1, 2)
    hflip = hflip * jnp.array([-1.0, 1.0]).reshape(1, 1, 1, 2)
    return (plain + vflip + hflip) / 3.0


# --- weight import --------------------------------------------------------------------------------

def _princeton_to_torchvision_key(key: str) -> str:
    """torchvision name of a princeton-vl/RAFT key; block norms come back as "__norm__." keys
    that `princeton_to_torchvision` resolves (their index depends on the block type)."""
    key = key.removeprefix("module.")
    parts = key.split(".")
    net = {"fnet": "feature_encoder", "cnet": "context_encoder"}.get(parts[0])
    if net is not None:
        rest = parts[1:]
        if rest[0] == "conv1":
            return ".".join([net, "convnormrelu", "0", *rest[1:]])
        if rest[0] == "norm1":
            return ".".join([net, "convnormrelu", "1", *rest[1:]])
        if rest[0] == "conv2":
            return ".".join([net, "conv", *rest[1:]])
        if re.fullmatch(r"layer\d", rest[0]):
            layer, block, name = rest[0], rest[1], rest[2]
            tail = rest[3:]
            m = re.fullmatch(r"(conv|norm)(\d)", name)
            if name == "downsample":
                return ".".join([net, layer, block, "downsample", *tail])
            if m:
                kind, idx = m.group(1), m.group(2)
                if kind == "conv":
                    return ".".join([net, layer, block, f"convnormrelu{idx}", "0", *tail])
                return f"__norm__.{net}.{layer}.{block}.{idx}." + ".".join(tail)
        raise KeyError(f"unexpected princeton-vl RAFT key {key!r}")
    if parts[0] == "update_block":
        rest = parts[1:]
        enc = {"convc1": "convcorr1", "convc2": "convcorr2", "convf1": "convflow1",
               "convf2": "convflow2", "conv": "conv"}
        if rest[0] == "encoder":
            return ".".join(["update_block", "motion_encoder", enc[rest[1]], "0", *rest[2:]])
        if rest[0] == "gru":
            m = re.fullmatch(r"conv([zrq])(\d?)", rest[1])
            gru = f"convgru{m.group(2) or 1}"
            return ".".join(["update_block", "recurrent_block", gru, f"conv{m.group(1)}", *rest[2:]])
        if rest[0] == "flow_head":
            return ".".join(["update_block", "flow_head", *rest[1:]])
        if rest[0] == "mask":
            target = {"0": "convrelu.0", "2": "conv"}[rest[1]]
            return ".".join(["mask_predictor", target, *rest[2:]])
    raise KeyError(f"unexpected princeton-vl RAFT key {key!r}")


def princeton_to_torchvision(state_dict: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Rename a princeton-vl/RAFT state dict (with or without `module.`) to torchvision names.

    princeton blocks name their norms norm1..norm3 (residual) or norm1..norm4 (bottleneck); the
    last one of a strided block is the shortcut's norm and appears twice (also as
    downsample.1), so it is dropped there.
    """
    out, norms = {}, {}
    for key, value in state_dict.items():
        if key.endswith("num_batches_tracked"):
            continue
        new = _princeton_to_torchvision_key(key)
        if new.startswith("__norm__."):
            _, net, layer, block, idx, tail = new.split(".", 5)
            norms[(net, layer, block, int(idx), tail)] = value
        else:
            out[new] = value
    blocks = {(n, la, bl) for (n, la, bl, _, _) in norms}
    for net, layer, block in blocks:
        has_down = any(k.startswith(f"{net}.{layer}.{block}.downsample.1.") for k in out)
        idxs = sorted({i for (n, la, bl, i, _) in norms if (n, la, bl) == (net, layer, block)})
        for (n, la, bl, i, tail), value in norms.items():
            if (n, la, bl) != (net, layer, block):
                continue
            if has_down and i == idxs[-1]:
                continue  # alias of downsample.1
            out[f"{net}.{layer}.{block}.convnormrelu{i}.1.{tail}"] = value
    return out


def _torchvision_target(key: str) -> tuple[str, tuple[str, ...], str] | None:
    """(collection, flax path, leaf kind) of a torchvision RAFT key; None to skip."""
    parts = key.split(".")
    leaf = parts[-1]
    if leaf == "num_batches_tracked":
        return None
    if parts[0] in ("feature_encoder", "context_encoder"):
        net, rest = parts[0], parts[1:-1]
        if rest[0] == "convnormrelu":
            path = (net, "stem_conv" if rest[1] == "0" else "stem_norm")
        elif rest[0] == "conv":
            path = (net, "out_conv")
        else:
            block = f"{rest[0]}_{rest[1]}"
            name, idx = rest[2], rest[3]
            if name == "downsample":
                sub = "downsample_conv" if idx == "0" else "downsample_norm"
            else:
                n = name.removeprefix("convnormrelu")
                sub = f"conv{n}" if idx == "0" else f"norm{n}"
            path = (net, block, sub)
    elif parts[0] == "update_block":
        rest = parts[1:-1]
        if rest[0] == "motion_encoder":
            path = ("update", "motion_encoder", rest[1])
        elif rest[0] == "recurrent_block":
            # ConvGRU holds its kernels as ConvWeights (no Conv_0 level): grus_0, grus_1.
            gru = int(rest[1].removeprefix("convgru")) - 1
            return "params", ("update", f"grus_{gru}", rest[2]), {"weight": "kernel", "bias": "bias"}[leaf]
        elif rest[0] == "flow_head":
            path = ("update", f"flow_head_{rest[1]}")
        else:
            raise KeyError(key)
    elif parts[0] == "mask_predictor":
        path = ("upsampler", "mask_conv1" if parts[1] == "convrelu" else "mask_conv2")
    else:
        raise KeyError(key)
    if "norm" in path[-1]:
        path = path + ("BatchNorm_0",)
        kind = {"weight": ("params", "scale"), "bias": ("params", "bias"),
                "running_mean": ("batch_stats", "mean"), "running_var": ("batch_stats", "var")}[leaf]
        return kind[0], path, kind[1]
    return "params", path + ("Conv_0",), {"weight": "kernel", "bias": "bias"}[leaf]


def variable_shapes(variant: str) -> dict:
    """Shapes and dtypes of RAFT(variant)'s variables, without allocating them."""
    return dict(jax.eval_shape(
        functools.partial(RAFT(variant).init, iters=1),
        jax.random.key(0), jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 64, 64, 3)),
    ))


def from_torch_state_dict(state_dict: Mapping, variant: str = "large") -> dict:
    """Flax variables of `RAFT(variant)` from a torchvision or princeton-vl state dict.

    Accepts torch tensors or NumPy arrays; princeton-vl names (with or without `module.`) are
    detected and renamed. Strict: a missing or unexpected key raises, naming it.
    """
    sd = {k: np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v, dtype=np.float32)
          if not k.endswith("num_batches_tracked") else v for k, v in state_dict.items()}
    if any(k.removeprefix("module.").startswith(("fnet.", "cnet.")) for k in sd):
        sd = princeton_to_torchvision(sd)
    return import_state_dict(sd, _torchvision_target, variable_shapes(variant), f"RAFT({variant!r})")


def load_pth_state_dict(path) -> dict[str, np.ndarray]:
    """A `.pth` / `.ckpt` RAFT state dict as NumPy arrays (needs torch, the `torch` extra)."""
    try:
        import torch
    except ImportError as err:
        raise ImportError("reading .pth files needs torch: pip install 'jaxmvd[torch]'") from err
    obj = torch.load(str(path), map_location="cpu", weights_only=True)
    for wrapper in ("state_dict", "model"):
        if isinstance(obj, dict) and wrapper in obj and isinstance(obj[wrapper], dict):
            obj = obj[wrapper]
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(obj).__name__}")
    return {k: v.detach().cpu().numpy() for k, v in obj.items() if hasattr(v, "detach")}


def convert_pth_to_orbax(pth_path, out_dir, variant: str = "large"):
    """Convert an official RAFT checkpoint (princeton-vl, torchvision or the reference's
    raft.ckpt) into an orbax checkpoint of Flax variables at `out_dir` (absolute path made)."""
    from pathlib import Path

    import orbax.checkpoint as ocp

    variables = from_torch_state_dict(load_pth_state_dict(pth_path), variant)
    out = Path(out_dir).resolve()
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(out, variables)
    return out


def load_orbax_variables(ckpt_dir, variant: str = "large"):
    """Flax variables of RAFT(variant) restored from `convert_pth_to_orbax`'s output."""
    from pathlib import Path

    import orbax.checkpoint as ocp

    template = variable_shapes(variant)
    with ocp.StandardCheckpointer() as checkpointer:
        return checkpointer.restore(Path(ckpt_dir).resolve(), template)
