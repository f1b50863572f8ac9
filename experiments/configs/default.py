"""default: the main job. The DRN on rotation-compensated DIS triangulations of the embedded HoloLens
sample.

    python experiments/train.py                       # = --config default --workdir runs/default

Trains the `small` DRN (2.55 M parameters, surrogate IRM, K = 3 in training and evaluation),
1,600 steps of batch 4 on 128x160 crops, on embedded frames 0-139 (keyframes 2-137, 4 views at
offsets -2, -1, 1, 2), then evaluates on the held-out frames 150-199 (keyframes 152-197, views
from the same range: no frame is shared with training). Flow: OpenCV DIS on each view warped by the
known rotation first (`dis_rot`; no pretrained RAFT exists here; see docs/training.md). Normals:
of the triangulated depth. Loss: the Laplace NLL on the relative error (see
`jaxmvd.losses.refinement_loss`; the reference's absolute error is `--config.optim.loss_error=absolute`).

Hardware: this project's 2-core CPU. Time and what it reaches: docs/results/default_run.md.
"""

from ml_collections import config_dict


def get_config() -> config_dict.ConfigDict:
    c = config_dict.ConfigDict()
    c.name = "default"
    c.seed = 0
    c.data = config_dict.ConfigDict(dict(
        # Frame ranges "SEQ:START:STOP[:STRIDE]" (SEQ a catalogue name or a folder) and datasets
        # "dataset:ROOT[:SPLIT[:STRIDE]]" (every scene of a split), comma-separated, mixed.
        train="embedded:0:140",
        eval="embedded:150:200",
        # Held-out frames of the training sources on which sigma's post-hoc scale is fitted after
        # training (stored beside the checkpoint; evaluate and predict apply it); "": none.
        calibrate="embedded:140:150",
        # flow: dis_rot is DIS after warping each view by the known rotation (K R K^-1); on the three
        # sequences it triangulates 0.65-0.97x DIS's RMSE (docs/results/matching.md).
        size=(240, 320), policy="fixed", offsets=(), num_views=4, flow="dis_rot", normals="tri_depth",
        flip=True, cache=True,
        # none: each keyframe equally often; range: each training range equally often (epochs
        # repeat the smaller ranges), so that a long sequence does not dominate.
        balance="none",
        # DRN training only: e.g. ((-2, -1, 1, 2), (-4, -2, 2, 4)) triangulates each training
        # keyframe once per offset set; (): `offsets` alone.
        train_offsets=(),
        # DRN training only: random (h, w) crops of the training keyframes; (): whole keyframes.
        # 128x160 crops of the 240x320 keyframes make a step about a third as costly (benchmarks/
        # drn.py at batch 4: 0.47 s against 1.73 s), so 1,600 steps fit the main job's 15 minutes.
        train_crop=(128, 160),
        # DRN training only: each example's world scaled by s ~ logU(lo, hi), e.g. (0.5, 2.0)
        # (exact: multi-view geometry is scale-covariant); (): off. A no-op for the scale-free
        # DRN below (model.depth_scale=median) with the relative-error loss: it sees the same
        # example at every s.
        scale_augment=(),
        # DRN training only: each example's image through another colour camera (gamma, contrast,
        # channel gains, blur, noise); the geometry is unchanged. On: the network leans less on
        # the training camera's look (docs/results/transfer.md).
        photometric_augment=True,
        # DRN training only: each crop as a camera with focal lengths (fy, fx) times f ~ logU(lo, hi)
        # would see it, e.g. (0.8, 1.25); needs train_crop; (): off.
        zoom_augment=(),
        # Training reads a prepared cache of array_record shards through grain (jaxmvd prepare);
        # "": WORKDIR/cache/prepared, prepared by the run itself. Loader worker processes: 0 = none.
        prepared="", loader_workers=0,
        # A training scene that fails to open: reported and skipped (False) or the run stops (True).
        strict=False,
    ))
    # irm: surrogate | grad | grad_fo | solver | none (see jaxmvd.models.irm); the solver's steps
    # per IRM step and its adjoint (recursive: backprop through the unrolled steps; implicit: IFT).
    # depth_scale: none (metric inputs, the reference) | median (the scale-free pipeline: the DRN
    # works in units of each keyframe's median triangulated depth, outputs scaled back, and the
    # triangulation's gate and the depth clip are relative to the keyframe's scale: the sequence
    # scaled by s gives s times the depth and sigma; docs/models.md) | median_global (median, plus
    # one learned scale correction per keyframe; not scale-free); global_log_scale: with
    # median_global, also one learned log-scale (uncertainty) offset per keyframe. See
    # jaxmvd.models.DRN.
    # Inference only, both stored in the checkpoint (see docs/results/transfer.md for why these
    # values): keep_triangulation keeps the triangulated depth where its own relative error
    # residual / (sqrt_hessian * depth) is at most this (0: off); triangulation_sigma makes sigma
    # hypot(the network's, this * residual / sqrt_hessian) before the post-hoc scale (0: off).
    c.model = config_dict.ConfigDict(dict(irm="surrogate", iterations=3, eval_iterations=0, width="small",
                                          remat=False, solver_steps=4, solver_adjoint="recursive",
                                          depth_scale="median", global_log_scale=False,
                                          keep_triangulation=0.2, triangulation_sigma=1.0))
    c.optim = config_dict.ConfigDict(dict(steps=1600, batch_size=4, learning_rate=5e-4, schedule="cosine",
                                          warmup_steps=50, grad_clip=0.0, loss="laplace",
                                          loss_error="relative", scale_loss_weight=0.0, init=""))
    c.loop = config_dict.ConfigDict(dict(checkpoint_every=200, keep_checkpoints=3, num_devices=0,
                                         progress=True, kill_at_step=-1, nan_at_step=-1))
    # The flow stage (RAFT trained here; used when data.flow is raft or raft_flip): off, DIS is used.
    c.flow = config_dict.ConfigDict(dict(enabled=False, variant="small", init="", synthetic_steps=0,
                                         synthetic_scenes=16, real_steps=0, batch_size=4, views=2,
                                         learning_rate=4e-4, iters=6, eval_iters=12))
    # The joint stage (RAFT and the DRN fine-tuned together through the triangulation, after
    # both stages; needs data.flow raft or raft_flip): off. See jaxmvd.train.joint.
    c.joint = config_dict.ConfigDict(dict(enabled=False, steps=0, batch_size=2, raft_learning_rate=2e-5,
                                          drn_learning_rate=5e-5, flow_weight=1.0, iters=0,
                                          evaluate_before=True))
    # The normals stage (the small RGB -> normal net on GT-depth normals of the training frames),
    # run when data.normals is "network".
    c.normal_net = config_dict.ConfigDict(dict(steps=400, batch_size=4, learning_rate=1e-3))
    c.baseline_windows = (3, 5, 7, 11)  # the classical baseline's windows, chosen on training frames
    c.figures = True
    # True: compile fast rather than run fast (XLA optimisations off, RBG PRNG); for smoke runs.
    c.fast_compile = False
    return c
