"""Run settings: one frozen dataclass per config section, and `settings_from_dict`, which makes
them from a plain dict (a config's `to_dict()`). The library never sees the config object."""

from __future__ import annotations

from dataclasses import dataclass, field

from jaxmvd.data.dataset import parse_sources
from jaxmvd.data.keyframes import FrameRange
from jaxmvd.models.drn import DEPTH_SCALES
from jaxmvd.pipeline import check_gate, is_scale_free


@dataclass(frozen=True)
class LoopSettings:
    steps: int
    checkpoint_every: int = 100
    keep_checkpoints: int = 3
    num_devices: int = 0  # 0: every local device
    progress: bool = True
    # The gradient and the optimizer update as two programs (`make_train_step(split=True)`; one
    # device only, ignored under pmap): the IRM comparison's runs, whose gradient pairs then read
    # the gradient programs from the compilation cache.
    split_step: bool = False
    # Fault injection, for tests of resumption and of the non-finite guard (-1: off).
    kill_at_step: int = -1  # the process exits abruptly after this step, as if killed
    nan_at_step: int = -1  # this step's batch is made NaN

    def for_stage(self, steps: int) -> LoopSettings:
        """These settings for another stage of `steps` steps, without the fault injection."""
        return LoopSettings(steps=steps, checkpoint_every=self.checkpoint_every,
                            keep_checkpoints=self.keep_checkpoints, num_devices=self.num_devices,
                            progress=self.progress)


@dataclass(frozen=True)
class FlowSettings:
    enabled: bool = False
    variant: str = "small"  # RAFT variant
    init: str = ""  # orbax folder of RAFT weights to start from ("": random init)
    synthetic_steps: int = 0  # sequence loss on synthetic GT flow
    synthetic_scenes: int = 16
    real_steps: int = 0  # the paper's l_o on the posed training keyframes
    batch_size: int = 4  # pairs (synthetic) or keyframes (l_o) per global batch
    views: int = 2  # views per keyframe in an l_o batch
    learning_rate: float = 4e-4
    iters: int = 6  # RAFT iterations in training
    eval_iters: int = 12  # RAFT iterations when computing flows for the DRN and evaluation


@dataclass(frozen=True)
class JointSettings:
    enabled: bool = False
    steps: int = 0
    batch_size: int = 2  # keyframes per global batch (each with all data.num_views views)
    raft_learning_rate: float = 2e-5  # peak of RAFT's one-cycle schedule (REFERENCE §5.1's optimiser)
    drn_learning_rate: float = 5e-5  # Adam, cosine decay from this
    flow_weight: float = 1.0  # weight of l_o beside the DRN loss
    # RAFT iterations in the joint step; 0: flow.eval_iters, the flows the DRN was trained on and
    # is evaluated with (a first run at 6 against the DRN's 12 made both worse;
    # docs/results/raft_and_joint.md).
    iters: int = 0
    evaluate_before: bool = True  # also evaluate the stages before joint fine-tuning (eval_before_joint.*)


@dataclass(frozen=True)
class NormalSettings:
    steps: int = 400
    batch_size: int = 4
    learning_rate: float = 1e-3  # Adam, cosine decay from this


@dataclass(frozen=True)
class DataSettings:
    train: tuple[FrameRange, ...]
    eval: tuple[FrameRange, ...]
    size: tuple[int, int] = (240, 320)
    policy: str = "fixed"
    offsets: tuple[int, ...] = ()  # (): each sequence's default (`jaxmvd.data.catalog`)
    num_views: int = 4
    flow: str = "dis"
    normals: str = "tri_depth"
    flip: bool = True
    cache: bool = True
    balance: str = "none"  # none: every keyframe equally often | range: every training range equally often
    # DRN training only: each training keyframe triangulated once per offset set (views at
    # other baselines give other errors on the same image); (): `offsets` alone. Evaluation
    # always uses `offsets`.
    train_offsets: tuple[tuple[int, ...], ...] = ()
    # DRN training only: random (h, w) crops of the training keyframes at `size` (same pixel
    # scale, fewer pixels per step); (): whole keyframes. Evaluation always sees whole keyframes.
    train_crop: tuple[int, ...] = ()
    # The prepared training cache's folder (`jaxmvd prepare --out`); "": WORKDIR/cache/prepared.
    # Prepared there first when missing or incomplete.
    prepared: str = ""
    loader_workers: int = 0  # grain worker processes reading the cache (0: in the training process)
    strict: bool = False  # a training scene that fails to open stops the run (default: reported, skipped)
    # Held-out frames of the training sources on which the post-hoc sigma scale is fitted after
    # training (`jaxmvd.evaluation.refined.fit_calibration`); (): none, sigma stays raw.
    calibrate: tuple[FrameRange, ...] = ()
    # DRN training only: each example's world scaled by s ~ logU(lo, hi) (translations and
    # depths times s, `jaxmvd.train.data.scale_example`); (): off. The room's depth can then no
    # longer be learnt as such.
    scale_augment: tuple[float, ...] = ()
    # DRN training only: each example's image seen through another colour camera (gamma,
    # contrast, channel gains, blur, noise; `jaxmvd.train.data.photometric_example`); the geometry and
    # the normals are unchanged.
    photometric_augment: bool = False
    # DRN training only: each training crop as a camera with focal lengths fy, fx times
    # f ~ logU(lo, hi) (each drawn alone: zoom and aspect) would see it (`jaxmvd.train.data.zoomed_crop`;
    # the DRN sees no K); needs train_crop. (): off.
    zoom_augment: tuple[float, ...] = ()
    # The triangulation's depth gate relative to each keyframe's scale (the scale-free pipeline of
    # a DRN with model.depth_scale="median", `jaxmvd.pipeline.triangulate_keyframe`) instead of the
    # reference's metric (0.1, 10) m. Not a config entry: `settings_from_dict` sets it from the model.
    scale_free: bool = False

    def __post_init__(self):
        if self.train_crop:
            h, w = self.train_crop
            if h % 16 or w % 16 or not (0 < h <= self.size[0] and 0 < w <= self.size[1]):
                raise ValueError(f"config.data.train_crop={tuple(self.train_crop)} must fit inside "
                                 f"config.data.size={tuple(self.size)}, each side divisible by 16 (the DRN's "
                                 f"stride)")
        if self.scale_augment and not (len(self.scale_augment) == 2
                                       and 0 < self.scale_augment[0] < self.scale_augment[1]):
            raise ValueError(f"config.data.scale_augment={tuple(self.scale_augment)}: give (lo, hi) with "
                             "0 < lo < hi, or () for none")
        if self.zoom_augment:
            if not (len(self.zoom_augment) == 2 and 0 < self.zoom_augment[0] < self.zoom_augment[1]):
                raise ValueError(f"config.data.zoom_augment={tuple(self.zoom_augment)}: give (lo, hi) with "
                                 "0 < lo < hi, or () for none")
            lo = self.zoom_augment[0]
            if not self.train_crop or any(c / lo > s for c, s in zip(self.train_crop, self.size)):
                raise ValueError(f"config.data.zoom_augment={tuple(self.zoom_augment)} needs a train_crop "
                                 "whose window at the lowest zoom, crop / lo, fits inside "
                                 f"size={tuple(self.size)}")
        if self.balance not in ("none", "range"):
            raise ValueError(f"config.data.balance={self.balance!r}; use 'none' or 'range'")
        for o in self.train_offsets:
            if len(o) != self.num_views or 0 in o or len(set(o)) != len(o):
                raise ValueError(f"config.data.train_offsets: {tuple(o)} must be {self.num_views} distinct "
                                 f"non-zero frame offsets (config.data.num_views)")
        if self.train_offsets and self.policy != "fixed":
            raise ValueError("config.data.train_offsets needs config.data.policy='fixed' (the adaptive "
                             "policy chooses its views by baseline, not by offset)")


@dataclass(frozen=True)
class ModelSettings:
    irm: str = "surrogate"
    iterations: int = 3  # K in training
    eval_iterations: int = 0  # K at evaluation (0: as in training)
    width: str = "small"  # a DRN config name: tiny | small | reference
    remat: bool = False
    solver_steps: int = 4  # the `solver` IRM: optimistix steps per IRM step, and its adjoint
    solver_adjoint: str = "recursive"  # recursive (unrolled) | implicit (IFT)
    # none: metric inputs (the reference) | median: inputs in units of each keyframe's median
    # triangulated depth, outputs scaled back | median_global: median plus one learned scale
    # correction per keyframe (see jaxmvd.models.DRN)
    depth_scale: str = "none"
    global_log_scale: bool = False  # median_global: also one learned log-scale offset per keyframe
    # Inference only: keep the triangulated depth where its own first-order relative error
    # residual / (sqrt_hessian * depth) is at most this (`jaxmvd.pipeline.keep_triangulation`);
    # 0: the refined depth everywhere (the reference). Stored in the checkpoint's meta.
    keep_triangulation: float = 0.0
    # Inference only: sigma = hypot(the network's sigma, this * the triangulation's own depth
    # error residual / sqrt_hessian) (`jaxmvd.pipeline.add_triangulation_error`), before the
    # post-hoc scale is fitted; 0: the network's sigma alone (the reference). Stored in the meta.
    triangulation_sigma: float = 0.0

    def __post_init__(self):
        if self.depth_scale not in DEPTH_SCALES:
            raise ValueError(f"config.model.depth_scale={self.depth_scale!r}; use one of {DEPTH_SCALES}")
        check_gate(self.keep_triangulation, "config.model.keep_triangulation")
        check_gate(self.triangulation_sigma, "config.model.triangulation_sigma")
        if self.global_log_scale and self.depth_scale != "median_global":
            raise ValueError("config.model.global_log_scale=True needs "
                             "config.model.depth_scale=median_global")


@dataclass(frozen=True)
class OptimSettings:
    steps: int = 1000
    batch_size: int = 4  # global
    learning_rate: float = 1e-4
    schedule: str = "constant"  # constant (the reference) | cosine (with warm-up)
    warmup_steps: int = 0
    grad_clip: float = 0.0  # 0: none (the reference)
    loss: str = "laplace"  # laplace | l1 | laplace_decoupled (see jaxmvd.losses.refinement_loss)
    loss_error: str = "absolute"  # absolute (the reference) | relative
    # > 0: weight of `keyframe_scale_loss` on median_global's per-keyframe scale (DRN stage only)
    scale_loss_weight: float = 0.0
    # The DRN starts from this run's weights (a training WORKDIR or `jaxmvd convert`'s output;
    # "": random init), e.g. pretrained on synthetic scenes; the optimiser and the schedule start
    # afresh. A run that has checkpoints of its own resumes from them instead.
    init: str = ""


@dataclass(frozen=True)
class RunSettings:
    data: DataSettings
    model: ModelSettings = field(default_factory=ModelSettings)
    optim: OptimSettings = field(default_factory=OptimSettings)
    loop: LoopSettings = field(default_factory=lambda: LoopSettings(steps=0))
    flow: FlowSettings = field(default_factory=FlowSettings)
    joint: JointSettings = field(default_factory=JointSettings)
    normal_net: NormalSettings = field(default_factory=NormalSettings)
    seed: int = 0
    baseline_windows: tuple[int, ...] = (3, 5, 7, 11)
    figures: bool = True
    # Compile for speed of compiling, not of running (`apply_compile_settings`): for smoke runs,
    # whose small programs run a few times and whose numbers mean nothing.
    fast_compile: bool = False

    def __post_init__(self):
        if self.optim.scale_loss_weight < 0:
            raise ValueError(f"config.optim.scale_loss_weight={self.optim.scale_loss_weight} must be >= 0")
        if self.optim.scale_loss_weight > 0 and self.model.depth_scale != "median_global":
            raise ValueError("config.optim.scale_loss_weight > 0 needs "
                             "config.model.depth_scale=median_global (it supervises that head's scale)")
        if self.optim.scale_loss_weight > 0 and self.joint.enabled:
            raise ValueError("config.optim.scale_loss_weight applies to the DRN stage only; "
                             "the joint stage does not use it")


def settings_from_dict(c: dict) -> RunSettings:
    """RunSettings of a config dict with sections data, model, optim, loop (see experiments/configs)."""
    known = {"name", "seed", "data", "model", "optim", "loop", "flow", "joint", "normal_net",
             "baseline_windows", "figures", "fast_compile"}
    unknown = set(c) - known
    if unknown:
        raise KeyError(f"unknown config entries {sorted(unknown)}")
    data = dict(c["data"])
    if "scale_free" in data:
        raise KeyError("config.data.scale_free is not a config entry: config.model.depth_scale='median' "
                       "makes the whole pipeline scale-free")
    model = ModelSettings(**c.get("model", {}))
    data["scale_free"] = is_scale_free(model.depth_scale)
    sources = data.pop("sources", None)
    if sources is not None:  # {source: frame ranges or "dataset:..."; "": left out} -> the training list
        if data.get("train"):
            raise ValueError("config.data.train and config.data.sources both give the training data: "
                             "give one")
        data["train"] = ",".join(str(v) for v in dict(sources).values() if v)
    data["train"], data["eval"] = parse_sources(data["train"]), parse_sources(data["eval"])
    data["calibrate"] = parse_sources(data.get("calibrate", ""))
    if not data["train"]:
        raise ValueError("config.data.train names no frame range")
    for key in ("size", "offsets", "train_crop", "scale_augment", "zoom_augment"):
        if key in data:
            data[key] = tuple(data[key])
    if "train_offsets" in data:
        data["train_offsets"] = tuple(tuple(o) for o in data["train_offsets"])
    optim = OptimSettings(**c.get("optim", {}))
    loop = LoopSettings(steps=optim.steps, **c.get("loop", {}))
    extra = {k: (tuple(c[k]) if k == "baseline_windows" else c[k])
             for k in ("baseline_windows", "figures", "fast_compile") if k in c}
    flow = FlowSettings(**c.get("flow", {}))
    joint = JointSettings(**c.get("joint", {}))
    normal_net = NormalSettings(**c.get("normal_net", {}))
    return RunSettings(DataSettings(**data), model, optim, loop, flow, joint,
                       normal_net, c.get("seed", 0), **extra)


def apply_compile_settings(s: RunSettings) -> None:
    """With `s.fast_compile`, XLA's optimisation passes off and JAX's RBG PRNG (an init's
    hundreds of threefry random-bit kernels compile slowly): the smoke comparison took 3:34
    instead of 4:22 with them, its programs running a little slower. This process's later
    programs all compile so. Only the initial weights' random bits change. Without it, nothing
    is touched."""
    if not s.fast_compile:
        return
    import jax

    jax.config.update("jax_disable_most_optimizations", True)
    jax.config.update("jax_default_prng_impl", "unsafe_rbg")
