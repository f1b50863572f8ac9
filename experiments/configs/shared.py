"""shared: the DRN on DIS triangulations of the real sequences in ../shared/data.

    python experiments/train.py --config shared --workdir runs/shared

Trains the `small` DRN (as `default`) on HoloLens frames 0-149 and 7-Scenes RedKitchen frames
0-399 (each with its own offsets: HoloLens -2, -1, 1, 2; 7-Scenes -6, -3, 3, 6), evaluates on
HoloLens 150-199 and 7-Scenes 400-499 (views inside each range: no frame is shared).
2,500 steps of global batch 4, about 55 minutes on this project's 2-core CPU with nothing else
running (training 3,006 s, 1.1-1.3 s per step at 240x320; data 93 s, evaluation 207 s).

What it reaches on the held-out ranges (7-Scenes with the colour camera's K; docs/results/shared.md, "7-Scenes
intrinsics"): 7-Scenes RMSE 0.311 m (0.64x the DIS triangulation's), abs_rel 0.095, δ<1.25
92.3 %; HoloLens RMSE 0.543 m (0.65x), abs_rel 0.223, but δ<1.25 61.4 % against the
triangulation's 65.3 % (64.2 % with `--config.data.balance=range
--config.optim.loss=laplace_decoupled`, which keeps 7-Scenes at 0.76x the triangulation's
RMSE). `--config.model.depth_scale=median` reverses the trade-off (HoloLens
0.425 m, δ<1.25 75.7 %; 7-Scenes only 0.93x the triangulation's RMSE);
`--config.model.depth_scale=median_global` (one learned scale correction per keyframe on top)
reaches HoloLens 0.457 m / 72.0 % and 7-Scenes 0.90x: its corrections do not generalise. With
`--config.model.global_log_scale=True` too: HoloLens 0.440 m / 75.8 %, 7-Scenes 0.89x, and sigma
earns 31 % / 29 % of the oracle's gain at 90 % kept (target 50 %). Adding
`--config.optim.scale_loss_weight=1.0` (the global head supervised by each keyframe's scale
error): HoloLens 0.430 m / 74.7 %, 7-Scenes 0.91x; sigma 20 % / 31 %.
"""

from ml_collections import config_dict

from experiments.configs import default


def get_config() -> config_dict.ConfigDict:
    c = default.get_config()
    c.data.train_crop = ()  # whole keyframes, as its numbers were measured
    c.model.depth_scale = "none"  # metric inputs, as its numbers were measured
    c.name = "shared"
    c.data.train = "hololens_dvmvs:0:150,7scenes_redkitchen:0:400"
    c.data.eval = "hololens_dvmvs:150:200,7scenes_redkitchen:400:500"
    c.data.calibrate = ""  # no held-out frames of these sources outside eval: sigma stays raw
    c.optim.steps = 2500
    c.optim.warmup_steps = 100
    c.loop.checkpoint_every = 250
    return c
