"""The real sequences the experiments run on, with their fixed neighbour offsets.

Offsets are in file indices: the HoloLens files are already ~8 cm apart, the 7-Scenes files
are every 2nd Kinect frame (so -6 here is -12 original frames, ~0.4 s).
"""

from pathlib import Path

from jaxmvd.data import EMBEDDED_SAMPLE

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SEQUENCES = {
    "embedded": (EMBEDDED_SAMPLE, (-2, -1, 1, 2)),
    "hololens_dvmvs": (SHARED / "hololens_dvmvs", (-2, -1, 1, 2)),
    "7scenes_redkitchen": (SHARED / "7scenes_redkitchen", (-6, -3, 3, 6)),
    "scannet_scene0707_00": (SHARED / "scannet_scene0707_00", (-4, -2, 2, 4)),
}
