"""transfer_hololens: train on one real source (HoloLens), evaluate on another (7-Scenes).

    python experiments/transfer.py --sources transfer_hololens
    python experiments/train.py --config transfer_hololens          # the training run alone

The default run itself (the embedded sample is these HoloLens frames): small DRN, surrogate IRM,
K = 3, 128x160 crops of 240x320 keyframes, 1,600 steps on frames 0-139 (offsets -2, -1, 1, 2);
sigma's post-hoc scale fitted on frames 140-149; held out: frames 150-199 of the same source.
`transfer.targets`: the sequences of other sources it is scored on by experiments/transfer.py
(7-Scenes RedKitchen 400-499, its own offsets -6, -3, 3, 6 and the colour camera's K), never
seen in training.
"""

from ml_collections import config_dict

from experiments.configs import default


def get_config() -> config_dict.ConfigDict:
    c = default.get_config()
    c.name = "transfer_hololens"
    c.data.train = "hololens_dvmvs:0:140"
    c.data.calibrate = "hololens_dvmvs:140:150"
    c.data.eval = "hololens_dvmvs:150:200"
    c.transfer = config_dict.ConfigDict(dict(targets="7scenes_redkitchen:400:500"))
    return c
