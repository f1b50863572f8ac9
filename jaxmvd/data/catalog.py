"""Named sequences: the embedded sample and the real samples beside the project in ../shared/data.

A name resolves to (folder, default neighbour offsets in file indices); anything else is taken
as a sequence folder. The HoloLens files are already ~8 cm apart; the 7-Scenes files are every
2nd Kinect frame (so -6 is -12 original frames, ~0.4 s). `JAXMVD_SHARED_DATA` overrides where
the shared samples are looked for.
"""

from __future__ import annotations

import os
from pathlib import Path

from jaxmvd.data import EMBEDDED_SAMPLE

DEFAULT_OFFSETS = (-2, -1, 1, 2)


def shared_data_dir() -> Path:
    """../shared/data beside the project checkout (or $JAXMVD_SHARED_DATA)."""
    env = os.environ.get("JAXMVD_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"


def _catalog() -> dict[str, tuple[Path, tuple[int, ...]]]:
    shared = shared_data_dir()
    return {
        "embedded": (EMBEDDED_SAMPLE, (-2, -1, 1, 2)),
        "hololens_dvmvs": (shared / "hololens_dvmvs", (-2, -1, 1, 2)),
        "7scenes_redkitchen": (shared / "7scenes_redkitchen", (-6, -3, 3, 6)),
        "scannet_scene0707_00": (shared / "scannet_scene0707_00", (-4, -2, 2, 4)),
    }


SEQUENCE_NAMES = tuple(_catalog())


def resolve_sequence(name_or_path: str | os.PathLike) -> tuple[Path, tuple[int, ...]]:
    """(folder, default offsets) of a catalogue name or a sequence folder."""
    catalog = _catalog()
    key = str(name_or_path)
    if key in catalog:
        path, offsets = catalog[key]
        if not path.is_dir():
            raise FileNotFoundError(f"sequence {key!r} is expected at {path}, which does not exist "
                                    "(set JAXMVD_SHARED_DATA to the folder holding the shared samples)")
        return path, offsets
    path = Path(key).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"{key!r} is neither a sequence folder nor one of {sorted(catalog)}")
    return path, DEFAULT_OFFSETS
