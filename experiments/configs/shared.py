"""shared: the DRN on DIS triangulations of the real sequences in ../shared/data.

    python experiments/train.py --config shared --workdir runs/shared

Trains the `small` DRN (as `default`) on HoloLens frames 0-149 and 7-Scenes RedKitchen frames
0-399 (each with its own offsets: HoloLens -2, -1, 1, 2; 7-Scenes -6, -3, 3, 6), evaluates on
HoloLens 150-199 and 7-Scenes 400-499 (views inside each range: no frame is shared).
2,500 steps of global batch 4. Sized for about 60 minutes on this project's 2-core CPU
(1.1 s per step at 240x320); not measured yet (see the README).
"""

from ml_collections import config_dict

from experiments.configs import default


def get_config() -> config_dict.ConfigDict:
    c = default.get_config()
    c.name = "shared"
    c.data.train = "hololens_dvmvs:0:150,7scenes_redkitchen:0:400"
    c.data.eval = "hololens_dvmvs:150:200,7scenes_redkitchen:400:500"
    c.optim.steps = 2500
    c.optim.warmup_steps = 100
    c.loop.checkpoint_every = 250
    return c
