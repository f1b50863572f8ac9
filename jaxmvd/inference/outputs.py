"""Files people use: depth as 16-bit PNG (millimetres) and NPY (metres), uncertainty maps, a
per-keyframe panel, and one coloured point cloud (binary PLY) fused over keyframes."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import cv2
import numpy as np

from jaxmvd.geometry.host import transform, unproject

MM_PER_M = 1000.0
UINT16_MAX = 65535


def _atomic(path: Path, write) -> Path:
    """Write via a temporary file (named by this process) and rename: an interrupted run, or a
    full disk, never leaves half a file, and two writers never share a temporary."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_json(path: Path, data) -> Path:
    """`data` as indented JSON, atomically (`_atomic`)."""
    text = json.dumps(data, indent=2, default=list) + "\n"
    return _atomic(path, lambda tmp: tmp.write_text(text))


def read_json(path: Path, what: str):
    """A JSON file this package wrote, or a ValueError naming it when it cannot be read (empty
    or cut short: a run stopped while writing it, e.g. on a full disk)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path} ({what}) cannot be read: {err}. Delete it (or its folder) to start "
                         "again") from None


def sequence_inputs(seq) -> tuple[set[Path], set[Path]]:
    """(folders, files), resolved (symlinks followed): what a sequence reads from. The folders are
    its root and those of its image and depth files."""
    files = {Path(p).resolve() for p in [*getattr(seq, "image_paths", ()), *(getattr(seq, "depth_paths", None)
                                                                              or ())]}
    folders = {p.parent for p in files}
    root = Path(str(getattr(seq, "root", "")))
    if root.is_dir():
        folders.add(root.resolve())
    return folders, files


def check_out_folder(out: Path, seq, flag: str = "--out") -> None:
    """A ValueError when `out` is, or lies inside, a folder the sequence reads from: its files
    (depth/NAME.png in the ScanNet and DeepVideoMVS layouts) would land among the inputs, and
    could replace the ground truth."""
    target = Path(out).resolve()
    folders, _ = sequence_inputs(seq)
    for folder in sorted(folders):
        if target == folder or folder in target.parents:
            raise ValueError(f"{flag} {out} is {'' if target == folder else 'inside '}{folder}, a folder the "
                             f"sequence reads from: its files would land among the sequence's own (and could "
                             "replace its depth maps). Choose a folder outside the sequence")


def refuse_inputs(paths, protected: set[Path]) -> None:
    """A ValueError when a path about to be written is one of the sequence's input files."""
    for path in paths:
        if Path(path).resolve() in protected:
            raise ValueError(f"{path} is one of the sequence's input files ({Path(path).resolve()}); "
                             "nothing is written over it. Choose an --out outside the sequence")


def check_writable(folder: Path, flag: str = "--out") -> None:
    """Make `folder` (and its parents) and write a probe file there, or a ValueError naming the
    folder: before any loading, not after it."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write_test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"{flag} {folder}: cannot write there ({err.strerror or err})") from None


@contextlib.contextmanager
def folder_lock(folder: Path, what: str = "predict"):
    """Hold OUT/.jaxmvd.lock while writing: a second command into the same folder is refused
    ("another predict is writing here") instead of mixing its files with the first one's."""
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".jaxmvd.lock", "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"{folder}: another {what} is writing here; wait for it to finish, or use "
                             "another folder") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def write_depth_png(path: Path, depth_m: np.ndarray) -> Path:
    """uint16 PNG in millimetres (0 = no depth; depths beyond 65.535 m saturate)."""
    depth_m = np.nan_to_num(np.asarray(depth_m, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.clip(np.round(depth_m * MM_PER_M), 0, UINT16_MAX).astype(np.uint16)

    def write(tmp):
        if not cv2.imwrite(str(tmp), mm):
            raise OSError(f"cannot write {path}")

    return _atomic(path, write)


def read_depth_png(path: Path) -> np.ndarray:
    """Metres from `write_depth_png`'s millimetre PNG."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise ValueError(f"{path} is not a 16-bit depth PNG")
    return raw.astype(np.float32) / MM_PER_M


def write_npy(path: Path, array: np.ndarray) -> Path:
    return _atomic(path, lambda tmp: np.save(tmp, np.asarray(array, np.float32)))


def write_colour_map(path: Path, values: np.ndarray, vmax: float, cmap: str = "magma") -> Path:
    """A colour PNG of `values` in [0, vmax] (NaN black)."""
    import matplotlib

    rgba = matplotlib.colormaps[cmap](np.clip(np.nan_to_num(values, nan=0.0) / vmax, 0, 1))
    rgb = (255 * rgba[..., :3]).astype(np.uint8)
    rgb[~np.isfinite(values)] = 0

    def write(tmp):
        if not cv2.imwrite(str(tmp), rgb[..., ::-1]):
            raise OSError(f"cannot write {path}")

    return _atomic(path, write)


def backproject(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """World points [N, 3] (float64) of the pixels `keep` [H, W] of a z-depth map."""
    return transform(unproject(depth, K)[keep], cam_to_world)


def write_point_cloud(path: Path, points: np.ndarray, colours: np.ndarray, sigma: np.ndarray | None = None,
                      units: str = "metres") -> Path:
    """Binary little-endian PLY: x y z (float32), red green blue (uchar), sigma (float32), in
    `units` (metres, or a reconstruction's own units: said in a header comment)."""
    from plyfile import PlyData, PlyElement

    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if sigma is not None:
        fields.append(("sigma", "f4"))
    vertex = np.empty(len(points), dtype=fields)
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colours[:, i]
    if sigma is not None:
        vertex["sigma"] = sigma
    data = PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<",
                   comments=[f"jaxmvd units: {units}"])
    return _atomic(path, lambda tmp: data.write(str(tmp)))
