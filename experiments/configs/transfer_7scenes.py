"""transfer_7scenes: train on one real source (7-Scenes RedKitchen), evaluate on another (HoloLens).

    python experiments/transfer.py --sources transfer_7scenes

The default recipe (as transfer_hololens) on 7-Scenes frames 0-379 (offsets -6, -3, 3, 6; the
colour camera's K); sigma's post-hoc scale fitted on frames 380-399; held out: frames 400-499.
`transfer.targets`: HoloLens frames 150-199 (offsets -2, -1, 1, 2), never seen in training.
"""

from ml_collections import config_dict

from experiments.configs import default


def get_config() -> config_dict.ConfigDict:
    c = default.get_config()
    c.name = "transfer_7scenes"
    c.data.train = "7scenes_redkitchen:0:380"
    c.data.calibrate = "7scenes_redkitchen:380:400"
    c.data.eval = "7scenes_redkitchen:400:500"
    c.transfer = config_dict.ConfigDict(dict(targets="hololens_dvmvs:150:200"))
    return c
