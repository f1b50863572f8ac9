"""A posed RGB(-D) sequence: lazily loaded frames with validated poses and intrinsics."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

# Tolerances for "rigid": poses written to text with 6-7 significant digits are orthonormal to
# about 1e-6; 1e-3 accepts those and rejects scaled, sheared or transposed-translation matrices.
ORTHONORMAL_TOL = 1e-3
BOTTOM_ROW_TOL = 1e-6


@dataclass(frozen=True)
class Frame:
    """One frame. image: uint8 [H, W, 3] RGB; depth: float32 metres, 0 = invalid, or None;
    cam_to_world: float64 [4, 4]; K: float64 [3, 3] for `image`; depth_K: K for `depth`."""

    image: np.ndarray
    depth: np.ndarray | None
    cam_to_world: np.ndarray
    K: np.ndarray
    name: str
    depth_K: np.ndarray | None = None


def check_pose(pose, where: str) -> np.ndarray:
    """A float64 4x4 rigid camera-to-world pose, or a ValueError naming `where`."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{where}: pose must be 4x4, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError(f"{where}: pose has non-finite entries:\n{pose}")
    if np.max(np.abs(pose[3] - [0, 0, 0, 1])) > BOTTOM_ROW_TOL:
        raise ValueError(f"{where}: pose's last row is {pose[3]}, not [0 0 0 1]")
    rot = pose[:3, :3]
    if np.max(np.abs(rot.T @ rot - np.eye(3))) > ORTHONORMAL_TOL or np.linalg.det(rot) <= 0:
        raise ValueError(
            f"{where}: pose is not rigid (rotation block not orthonormal with det +1):\n{pose}"
        )
    return pose


def check_intrinsics(K, where: str) -> np.ndarray:
    """A float64 3x3 pinhole K (positive focal lengths, last row [0 0 1]), or a ValueError."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{where}: intrinsics must be a 3x3 matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{where}: intrinsics need finite entries and positive fx, fy:\n{K}")
    if np.max(np.abs(K[2] - [0, 0, 1])) > 1e-9 or abs(K[1, 0]) > 1e-9:
        raise ValueError(f"{where}: intrinsics are not an upper-triangular pinhole K:\n{K}")
    return K


def read_image(path: Path) -> np.ndarray:
    """uint8 RGB [H, W, 3] from any file OpenCV reads."""
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot decode image file {path}")
    return bgr[:, :, ::-1].copy()


def read_depth(path: Path, scale: float, invalid_values=(0,)) -> np.ndarray:
    """float32 metres from a 16-bit depth image (value / scale); `invalid_values` become 0."""
    if not path.is_file():
        raise FileNotFoundError(f"depth file not found: {path}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot decode depth file {path}")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"depth file {path} must be single-channel 16-bit, got {raw.dtype} {raw.shape}")
    invalid = np.isin(raw, invalid_values)
    return np.where(invalid, 0.0, raw / scale).astype(np.float32)


class Sequence:
    """Frames of one posed sequence. `len(seq)`, `seq[i]` -> Frame (loaded on access).

    Poses and intrinsics are read and validated when the sequence is opened; images and depth
    maps are read on access and checked against the sequence's image and depth sizes.
    """

    def __init__(
        self,
        root: Path,
        fmt: str,
        names: list[str],
        image_paths: list[Path],
        cam_to_world: np.ndarray,
        intrinsics: np.ndarray,
        depth_paths: list[Path] | None = None,
        depth_reader: Callable[[Path], np.ndarray] | None = None,
        depth_intrinsics: np.ndarray | None = None,
    ):
        n = len(names)
        counts = {"images": len(image_paths), "poses": len(cam_to_world)}
        if depth_paths is not None:
            counts["depth maps"] = len(depth_paths)
        if len(intrinsics) != n:
            counts["intrinsics"] = len(intrinsics)
        if any(c != n for c in counts.values()):
            raise ValueError(f"{root}: frame counts differ: {counts} for {n} frame names")
        if n == 0:
            raise ValueError(f"{root}: the sequence has no frames")
        self.root, self.format, self.names = Path(root), fmt, list(names)
        self.image_paths, self.depth_paths = list(image_paths), depth_paths
        self._depth_reader = depth_reader
        self.cam_to_world = np.stack(
            [check_pose(p, f"{root} frame {name}") for p, name in zip(cam_to_world, names)]
        )
        self.intrinsics = np.stack(
            [check_intrinsics(k, f"{root} frame {name}") for k, name in zip(intrinsics, names)]
        )
        self.depth_intrinsics = None
        if depth_intrinsics is not None:
            self.depth_intrinsics = np.stack(
                [check_intrinsics(k, f"{root} depth of frame {name}")
                 for k, name in zip(depth_intrinsics, names)]
            )
        self._image_size = None
        self._depth_size = None

    def __len__(self) -> int:
        return len(self.names)

    @property
    def has_depth(self) -> bool:
        return self.depth_paths is not None

    def __getitem__(self, index: int) -> Frame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} outside a sequence of {len(self)} frames")
        index = index % len(self)
        image = read_image(self.image_paths[index])
        self._image_size = self._check_size(image.shape[:2], self._image_size, self.image_paths[index])
        depth, depth_K = None, None
        if self.depth_paths is not None:
            depth = self._depth_reader(self.depth_paths[index])
            self._depth_size = self._check_size(depth.shape, self._depth_size, self.depth_paths[index])
            depth_K = (self.intrinsics if self.depth_intrinsics is None else self.depth_intrinsics)[index]
            if self.depth_intrinsics is None and depth.shape != image.shape[:2]:
                raise ValueError(
                    f"depth {self.depth_paths[index]} is {depth.shape} but its image is "
                    f"{image.shape[:2]}, and the format gives no separate depth intrinsics"
                )
        return Frame(
            image=image, depth=depth, cam_to_world=self.cam_to_world[index].copy(),
            K=self.intrinsics[index].copy(), name=self.names[index],
            depth_K=None if depth_K is None else depth_K.copy(),
        )

    @staticmethod
    def _check_size(shape, expected, path):
        shape = tuple(shape)
        if expected is not None and shape != expected:
            raise ValueError(f"{path} is {shape[1]}x{shape[0]}, the sequence's others are "
                             f"{expected[1]}x{expected[0]} (W x H)")
        return shape

    def __repr__(self) -> str:
        return f"Sequence({str(self.root)!r}, format={self.format!r}, frames={len(self)})"
