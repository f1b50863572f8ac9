"""Depth-refinement network (DRN, REFERENCE §3) in Flax, NHWC.

Three ResNet-18 pyramid encoders (RGB, normals, [depth, rho, sigma_H]) are fused FPN-style into
one feature h_0 at H/4; initial heads give d_0 and the convex mask m_0; the IRM (`irm.py`)
updates h for K steps; every state is decoded to full-resolution depth (convex x4) and a log
Laplace scale (shared head, align_corners=True upsampling). H and W must be divisible by 16;
at 240x320 this is the reference network, and its `drn.ckpt` loads with
`from_reference_state_dict`.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxmvd.models.irm import IRM_STEPS, VARIANTS, Head, SolverStep
from jaxmvd.models.layers import Conv, convex_upsample, norm_partial, resize_align_corners, resize_bilinear
from jaxmvd.models.resnet import ResNetPyramid
from jaxmvd.models.weights import import_state_dict


@dataclass(frozen=True)
class DRNConfig:
    widths: tuple[int, int, int, int] = (64, 128, 256, 512)  # encoder stage channels
    hidden: int = 96  # channels of h
    head: int = 64  # hidden width of the depth, W and uncertainty decoders
    mask_head: int = 256  # hidden width of the convex-mask decoders


CONFIGS = {
    "reference": DRNConfig(),
    # For CPU training here: the same structure at 1/4 of the widths.
    "small": DRNConfig((16, 32, 64, 128), 24, 24, 64),
    # For tests and quick experiments: same structure, ~1/8 of the widths.
    "tiny": DRNConfig((8, 16, 32, 64), 16, 16, 32),
}
UPSAMPLE = 4  # h lives at H/4
MASK_CHANNELS = 9 * UPSAMPLE * UPSAMPLE


def lowres_triangulation(depth, confidence):
    """The IRM's fixed inputs at H/4 (REFERENCE pitfall 8), [B, H/4, W/4, 3].

    Depth by PyTorch nearest at 1/4: pixel (4i, 4j). Confidences by PyTorch bilinear at 1/4
    (align_corners=False, no anti-aliasing): the mean of the 2x2 centre of each 4x4 block.
    """
    b, height, width, _ = depth.shape
    d = depth[:, ::UPSAMPLE, ::UPSAMPLE]
    blocks = confidence.reshape(b, height // UPSAMPLE, UPSAMPLE, width // UPSAMPLE, UPSAMPLE, 2)
    c = jnp.mean(blocks[:, :, 1:3, :, 1:3], axis=(2, 4))
    return jax.lax.stop_gradient(jnp.concatenate([d, c], axis=-1))


DEPTH_SCALES = ("none", "median", "median_global")
# Bound of the learned per-keyframe log-scale correction (depth_scale="median_global"): x4.5
# either way covers the held-out triangulated / GT median ratios measured (down to 0.30; a few
# HoloLens training keyframes reach 0.14) and keeps exp() far from overflow.
MAX_LOG_CORRECTION = 1.5


def median_depth_scale(depth):
    """Per-sample median of the valid (> 0) triangulated depths, [B, 1, 1, 1], held constant
    (stop_gradient): the scene scale that `DRN(depth_scale="median")` divides out."""
    flat = depth.reshape(depth.shape[0], -1)
    valid = flat > 0
    median = jnp.nanmedian(jnp.where(valid, flat, jnp.nan), axis=1)
    # No triangulated pixel (zero parallax everywhere): nanmedian is NaN; keep metric units.
    median = jnp.where(jnp.any(valid, axis=1), median, 1.0)
    return jax.lax.stop_gradient(median).reshape(-1, 1, 1, 1)


class ConvBNReLU(nn.Module):
    features: int
    kernel: int = 1
    norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, x, train: bool):
        x = Conv(self.features, self.kernel, name="conv")(x)
        return nn.relu(self.norm(name="bn")(x, use_running_average=not train))


class ExtendedUpsample(nn.Module):
    """EU(c): 1x1 c -> c/2, BN, ReLU, 3x3 c/2 -> c/2, BN, ReLU, bilinear (align_corners=False)."""

    norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, x, size: tuple[int, int], train: bool):
        half = x.shape[-1] // 2
        x = ConvBNReLU(half, 1, self.norm, name="reduce")(x, train)
        x = ConvBNReLU(half, 3, self.norm, name="conv")(x, train)
        return resize_bilinear(x, size)


class FusionBranch(nn.Module):
    """z_i: channel reduction to hidden * 2^(i-1), then EU steps up to the x1 resolution."""

    level: int  # 1..4
    hidden: int
    norm: Callable = norm_partial()

    @nn.compact
    def __call__(self, features, sizes, train: bool):
        x = ConvBNReLU(self.hidden * 2 ** (self.level - 1), 1, self.norm,
                       name="channel_reduction")(features, train)
        for step, size in enumerate(reversed(sizes[: self.level - 1]), 1):
            x = ExtendedUpsample(self.norm, name=f"extended_upsample{step}")(x, size, train)
        return x


class DRN(nn.Module):
    """The depth-refinement network with the IRM variant `irm` run for `iterations` steps.

    `apply(variables, image, normals, depth, confidence, train=False)`: image [B, H, W, 3] in [0, 1],
    normals [B, H, W, 3], depth [B, H, W, 1] (triangulated, 0 invalid), confidence [B, H, W, 2]
    (residual, sqrt Hessian, raw). Returns a dict with `depth` and `log_scale`, each
    [K+1, B, H, W, 1] (entry 0 from the initial heads), and `irm_cost` [K, B, 2]: the weighted
    LS cost per valid pixel before and after each step, `irm_converged` [K, B] (False where the
    `solver` variant's solve ran out of steps; True for the learned variants). K = 0 for irm="none".
    With train=True pass mutable=["batch_stats"].

    `depth_scale="median"` (not the reference) makes the network equivariant to the scene's
    scale: each sample's triangulated depth and residual (both metres; sqrt Hessian is
    dimensionless) are divided by the median triangulated depth s, the network works in those
    units, and its depths are multiplied by s again (log-scales shifted by log s, unless
    `relative_log_scale`, where they model |d - d*| / d*, which s does not change). A network
    trained on one room then cannot carry that room's metric depths over to another.

    `depth_scale="median_global"` (not the reference) keeps those per-pixel units but lets one
    learned scalar per keyframe correct the scale: a small head on the pooled coarsest features
    of all three encoders and log s predicts log c (zero at initialisation, bounded by
    MAX_LOG_CORRECTION), and the outputs are multiplied by s * c. It is for triangulations whose
    median is itself wrong (near-pure rotation: the triangulated median can be a third of the
    true one). Measured on the `shared` config it did not help: the per-pixel path fits the scale
    of training keyframes itself, and neither generalises to held-out ones (docs/results/shared.md).
    `outputs["log_correction"]` [B] holds log c. With `global_log_scale` the same head also
    predicts one log-scale offset per keyframe, added to every pixel's log-scale: a keyframe
    whose scale is in doubt is uncertain as a whole, which a per-pixel head with a local view
    cannot tell.
    """

    irm: str = "surrogate"
    iterations: int = 5
    config: str | DRNConfig = "reference"
    remat: bool = False  # jax.checkpoint each IRM step: training memory O(1) in K
    solver_steps: int = 4  # the `solver` variant's fields (`jaxmvd.models.irm.SolverStep`)
    solver_adjoint: str = "recursive"
    solver_prox: float = SolverStep.prox
    solver_rtol: float = SolverStep.rtol
    solver_atol: float = SolverStep.atol
    axis_name: str | None = None  # pmap axis for synchronised batch statistics
    # None: unrolled scan, unless remat. XLA:CPU runs the backward pass of a rolled scan ~10x
    # slower (K = 3 loss gradient: 30 s rolled, 1.8 s unrolled), but in an unrolled scan XLA undoes
    # the checkpointing (K = 5 peak temporaries: 294 / 302 MiB unrolled without / with remat,
    # 236 MiB rolled with remat). True = unrolled, an int n = n steps per rolled iteration.
    unroll: bool | int | None = None
    depth_scale: str = "none"  # none (the reference: metric inputs) | median (see above)
    relative_log_scale: bool = False  # log_scale models the relative error (no log s shift)
    global_log_scale: bool = False  # median_global only: also a per-keyframe log-scale offset

    # Fields that change no variable (tests/test_drn.py checks by eval_shape), and IRM variants
    # with another's variables: an init of the canonical model gives every such DRN the same
    # variables from the same key, and the same program (one compile, one compile-cache entry).
    VARIABLE_FREE_FIELDS = ("iterations", "remat", "unroll", "solver_steps", "solver_adjoint", "solver_prox",
                            "solver_rtol", "solver_atol")
    SAME_VARIABLES_AS = {"grad_fo": "grad"}

    def for_init(self) -> DRN:
        """This DRN with K = 1 and the defaults of the fields that change no variable."""
        defaults = {f.name: f.default for f in dataclasses.fields(DRN) if f.name in self.VARIABLE_FREE_FIELDS}
        return self.clone(**{**defaults, "iterations": 1}, irm=self.SAME_VARIABLES_AS.get(self.irm, self.irm))

    def init_parts(self, image, normals, depth, confidence) -> list[tuple[nn.Module, tuple]]:
        """(module, init inputs) pairs whose inits, merged, are this DRN's variables: the trunk
        (this DRN with irm="none": encoders, fusion and heads) and the IRM's `update_block` alone.
        Flax draws a module's random numbers from the key and the module's path, so each part
        gets the values that this DRN's own init gives it (tests/test_drn.py checks it bitwise);
        the inputs are small stand-ins of the same batch and channels (no variable depends on
        the image size). So every DRN of one width shares one trunk program, the larger part of
        an init's compiling, and each IRM variant adds a small one."""
        b = image.shape[0]
        size = (32, 32)  # the smallest size the trunk's four halvings and convex upsampling take
        stand_in = [jnp.zeros((b, *size, x.shape[-1]), x.dtype) for x in (image, normals)]
        stand_in += [jnp.ones((b, *size, x.shape[-1]), x.dtype) for x in (depth, confidence)]
        parts = [(self.clone(irm="none", parent=None), tuple(stand_in))]
        if self.irm != "none":
            fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(DRN)
                      if f.init and f.name not in ("parent", "name")}
            parts.append((_UpdateBlockAlone(**fields, parent=None), tuple(stand_in)))
        return parts

    def _update_block(self, cfg: DRNConfig) -> nn.Module:
        """The IRM steps as one `nn.scan`, named `update_block` in the calling module."""
        step_class = IRM_STEPS[self.irm]
        fields = dict(hidden=cfg.hidden, head=cfg.head, mask_head=cfg.mask_head)
        if step_class is SolverStep:
            fields.update(max_steps=self.solver_steps, adjoint=self.solver_adjoint, prox=self.solver_prox,
                          rtol=self.solver_rtol, atol=self.solver_atol)
        step = nn.remat(step_class) if self.remat else step_class
        scan = nn.scan(step, variable_broadcast="params", split_rngs={"params": False},
                       in_axes=(0, nn.broadcast), length=self.iterations,
                       unroll=_scan_unroll(self.unroll, self.remat))
        return scan(**fields, name="update_block")

    @nn.compact
    def __call__(self, image, normals, depth, confidence, train: bool = False):
        cfg = CONFIGS[self.config] if isinstance(self.config, str) else self.config
        if self.irm not in VARIANTS:
            raise ValueError(f"unknown IRM variant {self.irm!r}; expected one of {VARIANTS}")
        _check_inputs(image, normals, depth, confidence)
        if self.depth_scale not in DEPTH_SCALES:
            raise ValueError(f"unknown depth_scale {self.depth_scale!r}; expected one of {DEPTH_SCALES}")
        if self.global_log_scale and self.depth_scale != "median_global":
            raise ValueError("global_log_scale needs depth_scale='median_global'")
        scale = median_depth_scale(depth) if self.depth_scale != "none" else None
        if scale is not None:
            depth = depth / scale
            confidence = jnp.concatenate([confidence[..., :1] / scale, confidence[..., 1:]], axis=-1)
        norm = norm_partial(self.axis_name)  # every BatchNorm syncs over axis_name under pmap
        encoders = [
            ResNetPyramid(cfg.widths, norm, name=f"resnet_{kind}")(x, train)
            for kind, x in (("rgb", image), ("normal", normals),
                            ("depth", jnp.concatenate([depth, confidence], axis=-1)))
        ]
        levels = [jnp.concatenate(feats, axis=-1) for feats in zip(*encoders)]  # (rgb, normal, depth)
        correction = offset = jnp.zeros((image.shape[0],), levels[-1].dtype)
        if self.depth_scale == "median_global":
            head = GlobalScaleHead(cfg.head, 1 + self.global_log_scale, name="global_scale")
            correction, *rest = head(levels[-1], jnp.log(scale))
            offset = rest[0] if rest else offset
        sizes = [x.shape[1:3] for x in levels]
        h0 = sum(FusionBranch(i, cfg.hidden, norm, name=f"feature{i}_upsampling")(x, sizes, train)
                 for i, x in enumerate(levels, 1))
        d0 = Head(cfg.head, 1, name="depth_feature_concat")(h0)
        m0 = Head(cfg.mask_head, MASK_CHANNELS, name="depth_upsampling")(h0)

        b = image.shape[0]
        k = 0 if self.irm == "none" else self.iterations
        hs, ds, ms = h0[None], d0[None], m0[None]
        costs = jnp.zeros((0, b, 2), h0.dtype)
        converged = jnp.zeros((0, b), bool)
        if k > 0:
            _, (h_k, d_k, m_k, costs, converged) = self._update_block(cfg)(
                (h0, d0, m0), None, lowres_triangulation(depth, confidence))
            hs = jnp.concatenate([hs, h_k], axis=0)
            ds = jnp.concatenate([ds, d_k], axis=0)
            ms = jnp.concatenate([ms, m_k], axis=0)

        merge = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731  [K+1, B, ...] -> [(K+1) B, ...]
        split = lambda x: x.reshape((k + 1, b) + x.shape[1:])  # noqa: E731
        depths = convex_upsample(merge(ds), merge(ms), UPSAMPLE)
        log_scales = UncertaintyHead(cfg.head, name="depth_output_uncertainty")(merge(hs), image.shape[1:3])
        depths, log_scales = split(depths), split(log_scales)
        log_scales = log_scales + offset.reshape(1, -1, 1, 1, 1)
        if scale is not None:  # back to metres
            scale = scale * jnp.exp(correction).reshape(-1, 1, 1, 1)
            depths = depths * scale[None]  # scale [B, 1, 1, 1]; outputs [K+1, B, H, W, 1]
            if not self.relative_log_scale:
                log_scales = log_scales + jnp.log(scale)[None]
        return {"depth": depths, "log_scale": log_scales, "irm_cost": costs,
                "irm_converged": converged, "log_correction": correction}


class _UpdateBlockAlone(DRN):
    """A DRN's `update_block` (its IRM steps) alone, on stand-in inputs, at the root as in the
    DRN: its init gives the update block the variables that the DRN's init gives it
    (`DRN.init_parts`)."""

    @nn.compact
    def __call__(self, image, normals, depth, confidence):
        cfg = CONFIGS[self.config] if isinstance(self.config, str) else self.config
        b, h, w = image.shape[0], image.shape[1] // UPSAMPLE, image.shape[2] // UPSAMPLE
        state = (jnp.zeros((b, h, w, cfg.hidden), image.dtype), jnp.ones((b, h, w, 1), image.dtype),
                 jnp.zeros((b, h, w, MASK_CHANNELS), image.dtype))
        return self._update_block(cfg)(state, None, lowres_triangulation(depth, confidence))


def _scan_unroll(unroll: bool | int | None, remat: bool) -> int:
    """lax.scan's unroll: 0 unrolls fully (True would give 1, i.e. rolled, when K = 1)."""
    if unroll is None:
        unroll = not remat
    if unroll is True:
        return 0
    return 1 if unroll is False else max(int(unroll), 1)


class GlobalScaleHead(nn.Module):
    """log c of `depth_scale="median_global"` (and the log-scale offset, outputs=2), each [B]:
    mean-pooled features and log s through a two-layer MLP whose last layer starts at zero (the
    network starts as `median`)."""

    hidden: int
    outputs: int = 1

    @nn.compact
    def __call__(self, features, log_median):
        x = jnp.concatenate([jnp.mean(features, axis=(1, 2)), log_median.reshape(-1, 1)], axis=-1)
        x = nn.relu(nn.Dense(self.hidden, name="dense1")(x))
        x = nn.Dense(self.outputs, kernel_init=nn.initializers.zeros, name="dense2")(x)
        # Bounded (tanh) so that an untrained or diverging head cannot send exp() to 0 or inf.
        return tuple(MAX_LOG_CORRECTION * jnp.tanh(x.T / MAX_LOG_CORRECTION))


class UncertaintyHead(nn.Module):
    """conv3x3 -> ReLU -> bilinear x4 (align_corners=True) -> conv1x1, shared by all iterations.

    The 1x1 conv runs before the upsampling: the two commute (bilinear weights sum to 1) and
    the conv then sees 16x fewer pixels."""

    hidden: int

    @nn.compact
    def __call__(self, h, size):
        x = Conv(1, 1, name="conv2")(nn.relu(Conv(self.hidden, 3, name="conv1")(h)))
        return resize_align_corners(x, size)


def _check_inputs(image, normals, depth, confidence):
    b, height, width = image.shape[:3]
    expected = {"image": 3, "normals": 3, "depth": 1, "confidence": 2}
    for name, x in zip(expected, (image, normals, depth, confidence)):
        if x.ndim != 4 or x.shape != (b, height, width, expected[name]):
            want = (b, height, width, expected[name])
            raise ValueError(f"DRN input {name} has shape {x.shape}; expected {want}")
    if height % 16 or width % 16:
        raise ValueError(f"DRN needs H and W divisible by 16, got {height}x{width}")


def variable_shapes(irm: str = "surrogate", config: str | DRNConfig = "reference", size=(240, 320)) -> dict:
    """Shapes and dtypes of DRN variables, without allocating them."""
    zeros = lambda c: jnp.zeros((1, *size, c))  # noqa: E731
    model = DRN(irm=irm, iterations=1, config=config)
    return dict(jax.eval_shape(functools.partial(model.init, train=False), jax.random.key(0),
                               zeros(3), zeros(3), zeros(1), zeros(2)))


def parameter_count(irm: str = "surrogate", config: str | DRNConfig = "reference") -> int:
    params = variable_shapes(irm, config)["params"]
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))


# --- weight import ---------------------------------------------------------------------------------

_BN_LEAVES = {"weight": ("params", "scale"), "bias": ("params", "bias"),
              "running_mean": ("batch_stats", "mean"), "running_var": ("batch_stats", "var")}


def _reference_target(key: str) -> tuple[str, tuple[str, ...], str] | None:
    """(collection, Flax module path, leaf) of a reference drn.ckpt key; None to skip."""
    *mods, leaf = key.split(".")
    if leaf == "num_batches_tracked":
        return None
    path: tuple[str, ...]
    kind = "conv"
    name = ".".join(mods)
    if m := re.fullmatch(r"resnet_(rgb|normal|depth)\.(conv1|bn1)", name):
        path, kind = (f"resnet_{m[1]}", m[2]), ("bn" if m[2] == "bn1" else "conv")
    elif m := re.fullmatch(r"resnet_(rgb|normal|depth)\.layer(\d)\.(\d)\."
                           r"(conv[12]|bn[12]|downsample\.[01])", name):
        sub = {"downsample.0": "downsample_conv", "downsample.1": "downsample_bn"}.get(m[4], m[4])
        path, kind = (f"resnet_{m[1]}", f"layer{m[2]}_{m[3]}", sub), ("bn" if "bn" in sub else "conv")
    elif m := re.fullmatch(r"feature(\d)_upsampling\.0\.channel_reduction\.([01])", name):
        path, kind = (f"feature{m[1]}_upsampling", "channel_reduction", ("conv", "bn")[int(m[2])]), \
            ("conv", "bn")[int(m[2])]
    elif m := re.fullmatch(r"feature(\d)_upsampling\.(\d)\.extended_upsample\.([0134])", name):
        sub = {"0": ("reduce", "conv"), "1": ("reduce", "bn"),
               "3": ("conv", "conv"), "4": ("conv", "bn")}[m[3]]
        path, kind = (f"feature{m[1]}_upsampling", f"extended_upsample{m[2]}", *sub), sub[1]
    elif m := re.fullmatch(r"(depth_feature_concat|depth_upsampling)\.([02])", name):
        path = (m[1], {"0": "conv1", "2": "conv2"}[m[2]])
    elif m := re.fullmatch(r"depth_output_uncertainty\.([03])", name):
        path = ("depth_output_uncertainty", {"0": "conv1", "3": "conv2"}[m[1]])
    elif m := re.fullmatch(r"update_block\.(convz|convr|convq)", name):
        path = ("update_block", m[1])
    elif m := re.fullmatch(r"update_block\.(depth_decoder|cvx_mask_decoder|weighted_ls_decoder)\.([02])",
                           name):
        path = ("update_block", m[1], {"0": "conv1", "2": "conv2"}[m[2]])
    else:
        raise KeyError(f"reference DRN key {key!r} has no counterpart in DRN(irm='surrogate')")
    if kind == "bn":
        if leaf not in _BN_LEAVES:
            raise KeyError(f"reference DRN key {key!r}: unknown BatchNorm entry {leaf!r}")
        col, flax_leaf = _BN_LEAVES[leaf]
        return col, path, flax_leaf
    if leaf not in ("weight", "bias"):
        raise KeyError(f"reference DRN key {key!r}: unknown conv entry {leaf!r}")
    return "params", path + ("Conv_0",), {"weight": "kernel", "bias": "bias"}[leaf]


def from_reference_state_dict(state_dict: Mapping) -> dict:
    """Flax variables of `DRN(irm="surrogate")` from the reference `drn.ckpt` state dict
    (REFERENCE §3.12; a `module.` prefix is stripped). Conv kernels OIHW -> HWIO; BN running
    statistics go to `batch_stats`. Strict: an unknown, missing or misshapen entry raises,
    naming it."""
    def target(key):
        return _reference_target(key.removeprefix("module."))

    return import_state_dict(state_dict, target, variable_shapes("surrogate"), "DRN")


def load_reference_checkpoint(path) -> dict:
    """Flax variables from the reference `drn.ckpt` file (needs torch, the `torch` extra)."""
    from jaxmvd.models.raft import load_pth_state_dict

    return from_reference_state_dict(load_pth_state_dict(path))
