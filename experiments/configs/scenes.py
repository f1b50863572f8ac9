"""scenes: the DRN across many rooms: DeMoN's SUN3D pairs (one view per keyframe) beside the two
rooms' sequences (4 views), through the prepared cache.

    python experiments/train.py --config scenes --workdir runs/scenes
    python experiments/train.py --config scenes --config.data.sources.redkitchen=""   # one room left out
    python experiments/train.py --config scenes \\
        --config.data.sources.sun3d=dataset:/data/demon/train:train.txt   # DeMoN's training pairs

Sources (`config.data.sources.*`; "" leaves one out):
- `sun3d`: DeMoN pairs in DPSNet's layout, `dataset:ROOT:LIST` (default: the 50 training pairs of
  experiments/splits/sun3d_drn_train.txt beside the shared SUN3D split; DPSNet's conversion of
  DeMoN's training set has the same layout). Each view of a pair is a keyframe, the other its view.
- `hololens`: frames 0-139 of the embedded HoloLens sample (views -2, -1, 1, 2).
- `redkitchen`: 7-Scenes RedKitchen frames 0-379, every 2nd a keyframe (views -6, -3, 3, 6).
Keyframes with one view and with four share batches: the DRN sees their triangulations, which the
cache holds, so nothing is compiled per view count.

sigma's post-hoc scale is fitted on held-out frames of every training source (the 10 SUN3D pairs of
experiments/splits/sun3d_calibrate.txt, HoloLens 140-149, RedKitchen 380-399), never on the
held-out scenes (experiments/splits/sun3d_heldout.txt). Evaluated at the end on the rooms' held-out
frames (embedded 150-199, RedKitchen 400-499); the held-out SUN3D pairs are scored with
`python experiments/evaluate.py --checkpoint runs/scenes ROOT --split
experiments/splits/sun3d_heldout.txt --protocol dpsnet`.

Scale-free (the default's DRN), photometric augmentation, 128x160 crops, 1,600 steps of batch 4
(what was measured: 14-19 minutes of training on 2 CPU cores with other jobs beside it, 3 of
preparing the cache).
Time and what it reaches: docs/results/scenes.md.
"""

from pathlib import Path

from ml_collections import config_dict

from experiments.configs import default
from jaxmvd.data.catalog import shared_data_dir

SPLITS = Path(__file__).resolve().parents[1] / "splits"


def get_config() -> config_dict.ConfigDict:
    c = default.get_config()
    c.name = "scenes"
    sun3d = shared_data_dir() / "demon_sun3d"
    # Plain DIS: on the held-out SUN3D pairs it triangulates better than dis_rot (abs_rel 0.371
    # against 0.401, docs/results/matching.md), and SUN3D is most of this recipe's scenes.
    c.data.flow = "dis"
    c.data.train = ""
    c.data.sources = config_dict.ConfigDict(dict(
        sun3d=f"dataset:{sun3d}:{SPLITS / 'sun3d_drn_train.txt'}",
        hololens="embedded:0:140",
        redkitchen="7scenes_redkitchen:0:380:2"))
    c.data.calibrate = (f"dataset:{sun3d}:{SPLITS / 'sun3d_calibrate.txt'},embedded:140:150,"
                        "7scenes_redkitchen:380:400")
    c.data.eval = "embedded:150:200,7scenes_redkitchen:400:500"
    c.optim.steps = 1600
    c.loop.checkpoint_every = 500
    return c
