"""Named sequences: the embedded sample and the real samples beside the project in ../shared/data.

A name resolves to (folder, default neighbour offsets in file indices, calibration overrides);
anything else is taken as a sequence folder (a catalogue sequence's own folder keeps its
offsets and calibration). The HoloLens files are already ~8 cm apart; the 7-Scenes files are
every 2nd Kinect frame (so -6 is -12 original frames, ~0.4 s). `JAXMVD_SHARED_DATA` overrides
where the shared samples are looked for.

7-Scenes' colour and depth come from the two Kinect v1 cameras, which 7-Scenes does not register
to each other. The sample's camera-intrinsics.txt (fx = fy = 585) is the depth camera's, the K
KinectFusion tracked with; the colour camera's nominal focal length is 525 px. Triangulating the
colour images with 585 biases every depth low, so the catalogue opens the sample with the colour
K 525 and the file's K for the depth maps, which are then resampled into the colour camera
(`jaxmvd.data.sample.depth_to_camera`; the ~2.5 cm offset between the cameras is ignored).
"""

from __future__ import annotations

import os
from pathlib import Path

from jaxmvd.data import EMBEDDED_SAMPLE
from jaxmvd.data.sequence import Sequence

DEFAULT_OFFSETS = (-2, -1, 1, 2)
# Kinect v1 colour camera, nominal (fx, fy, cx, cy) at 640x480; see the module docstring.
KINECT_V1_COLOR_INTRINSICS = (525.0, 525.0, 320.0, 240.0)


def shared_data_dir() -> Path:
    """../shared/data beside the project checkout (or $JAXMVD_SHARED_DATA)."""
    env = os.environ.get("JAXMVD_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"


def _catalog() -> dict[str, tuple[Path, tuple[int, ...], dict]]:
    shared = shared_data_dir()
    kitchen = shared / "7scenes_redkitchen"
    return {
        "embedded": (EMBEDDED_SAMPLE, (-2, -1, 1, 2), {}),
        "hololens_dvmvs": (shared / "hololens_dvmvs", (-2, -1, 1, 2), {}),
        "7scenes_redkitchen": (kitchen, (-6, -3, 3, 6), {
            "intrinsics": KINECT_V1_COLOR_INTRINSICS,
            "depth_intrinsics": kitchen / "camera-intrinsics.txt"}),
        "scannet_scene0707_00": (shared / "scannet_scene0707_00", (-4, -2, 2, 4), {}),
    }


SEQUENCE_NAMES = tuple(_catalog())


def _resolve(name_or_path) -> tuple[Path, tuple[int, ...], dict]:
    """(folder, default offsets, calibration overrides) of a catalogue name or a folder."""
    catalog = _catalog()
    key = str(name_or_path)
    if key in catalog:
        path, offsets, calibration = catalog[key]
        if not path.is_dir():
            raise FileNotFoundError(f"sequence {key!r} is expected at {path}, which does not exist "
                                    "(set JAXMVD_SHARED_DATA to the folder holding the shared samples)")
        return path, offsets, calibration
    path = Path(key).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"{key!r} is neither a sequence folder nor one of {sorted(catalog)}")
    for known, offsets, calibration in catalog.values():
        # A catalogue sequence given by its folder is the same data: same offsets and calibration.
        if known.is_dir() and known.resolve() == path.resolve():
            return path, offsets, calibration
    return path, DEFAULT_OFFSETS, {}


def catalogued(name_or_path) -> bool:
    """True for a catalogue name or a catalogue sequence's folder (which keep measured offsets)."""
    key = str(name_or_path)
    catalog = _catalog()
    if key in catalog:
        return True
    path = Path(key).expanduser()
    return path.is_dir() and any(p.is_dir() and p.resolve() == path.resolve() for p, _, _ in catalog.values())


def open_named(name_or_path: str | os.PathLike, format: str = "auto",  # noqa: A002 (open_sequence's name)
               **overrides) -> tuple[Sequence, tuple[int, ...]]:
    """(Sequence, default offsets) of a catalogue name or a folder, opened with the catalogue's
    calibration overrides; `overrides` (open_sequence's keyword arguments) replace them, and an
    override left at None keeps the catalogue's."""
    from jaxmvd.data.readers import open_sequence

    path, offsets, calibration = _resolve(name_or_path)
    kwargs = {**calibration, **{k: v for k, v in overrides.items() if v is not None}}
    return open_sequence(path, format, **kwargs), offsets
