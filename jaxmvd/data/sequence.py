"""A posed RGB(-D) sequence: lazily loaded frames with validated poses and intrinsics."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from jaxmvd.geometry.camera import scale_intrinsics

# Tolerances for "rigid": poses written to text with 6-7 significant digits are orthonormal to
# about 1e-6; 1e-3 accepts those and rejects scaled, sheared or transposed-translation matrices.
ORTHONORMAL_TOL = 1e-3
BOTTOM_ROW_TOL = 1e-6
POSE_CONVENTIONS = ("cam_to_world", "world_to_cam")


def _listing(names, limit: int = 10) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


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


# A complete JPEG ends with its end-of-image marker FF D9 (only padding after it). libjpeg decodes
# a truncated file with its missing rows grey and only prints "Premature end of JPEG file", so
# the marker is checked in the file's tail (FF D9 cannot occur inside entropy-coded data).
JPEG_EOI, JPEG_TAIL = b"\xff\xd9", 1024


def read_image(path: Path) -> np.ndarray:
    """uint8 RGB [H, W, 3] from any file OpenCV reads; a truncated JPEG is refused by name."""
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    data = np.fromfile(path, dtype=np.uint8)
    if data.size == 0:
        raise ValueError(f"image file {path} is empty")
    if data[:2].tobytes() == b"\xff\xd8" and JPEG_EOI not in data[-JPEG_TAIL:].tobytes():
        raise ValueError(f"image file {path} is a truncated JPEG (no end-of-image marker): its "
                         "missing part would decode as grey. Copy the file again from its source")
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot decode image file {path}")
    return bgr[:, :, ::-1].copy()


# A depth map whose farthest valid pixel is nearer than this is taken as a unit error: RGB-D
# sensors see nothing closer than ~0.2 m, and metres stored as integers read as a few mm.
MIN_PLAUSIBLE_MAX_DEPTH = 0.1


def read_npy_depth(path: Path, scale: float = 1.0) -> np.ndarray:
    """float32 depth from a .npy map (float16 or float32 [H, W], value / scale; DeMoN's and
    DPSNet's layout: metres, or the reconstruction's units); 0 and non-finite values are invalid
    (0). Any unit is accepted: a scale-free pipeline needs none."""
    try:
        raw = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read depth file {path}: {err}") from None
    if raw.ndim != 2 or raw.dtype.kind != "f":
        raise ValueError(f"depth file {path} must be a float [H, W] array, got {raw.dtype} {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(scale)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def read_depth(path: Path, scale: float, invalid_values=(0,)) -> np.ndarray:
    """float32 metres from a 16-bit depth image (value / scale); `invalid_values` become 0; a
    .npy file is read by `read_npy_depth`.

    Refuses 8-bit files (what OpenCV makes of a float array written to PNG) and maps whose
    values cannot be depths at this scale (metres stored as integers), saying what to do."""
    if not path.is_file():
        raise FileNotFoundError(f"depth file not found: {path}")
    if path.suffix.lower() == ".npy":
        return read_npy_depth(path, scale)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot decode depth file {path}")
    if raw.dtype == np.uint8:
        raise ValueError(
            f"depth file {path} is 8-bit: depth must be 16-bit (e.g. millimetres). OpenCV writes "
            "a float array to PNG as 8-bit, rounding and clipping it to 0..255, so metres lose "
            "all precision. Write `(depth_m * 1000).round().astype(np.uint16)` to PNG instead "
            "(and read it with --depth-scale 1000, the default)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"depth file {path} must be single-channel 16-bit, got {raw.dtype} {raw.shape}")
    invalid = np.isin(raw, invalid_values)
    depth = np.where(invalid, 0.0, raw / scale).astype(np.float32)
    if (~invalid).any() and depth.max() < MIN_PLAUSIBLE_MAX_DEPTH:
        top = int(raw[~invalid].max())
        raise ValueError(
            f"depth file {path}: its largest value is {top}, i.e. {top / scale * 1000:.1f} mm at "
            f"depth scale {scale:g} (values per metre); no scene is that close. Metres stored "
            f"as integers? Store millimetres (depth_m * 1000 as uint16), or pass the right "
            f"--depth-scale (depth_scale= in open_sequence)")
    return depth


def _header_size(path: Path) -> tuple[int, int] | None:
    """(H, W) from an image file's header (PIL reads no pixels), or None when it cannot be read
    (the frame's own read then names it)."""
    from PIL import Image, UnidentifiedImageError

    if Path(path).suffix.lower() == ".npy":
        try:
            shape = np.load(path, mmap_mode="r", allow_pickle=False).shape
        except (OSError, ValueError):
            return None
        return tuple(shape[:2]) if len(shape) == 2 else None
    try:
        with Image.open(path) as image:
            width, height = image.size
    except (OSError, UnidentifiedImageError, ValueError):
        return None
    return height, width


def check_sizes(root: Path, paths, what: str) -> tuple[int, int] | None:
    """The one (H, W) of every file in `paths`, read from their headers, or a ValueError naming
    the files whose size differs from the others' (the most common size is the reference, so the
    odd one out is named, not the first frame read)."""
    sizes = {}
    for path in paths:
        size = _header_size(path)
        if size is not None:
            sizes.setdefault(size, []).append(Path(path))
    if len(sizes) <= 1:
        return next(iter(sizes), None)
    usual = max(sizes, key=lambda k: len(sizes[k]))
    odd = [f"{p} is {size[1]}x{size[0]}" for size, ps in sizes.items() if size != usual for p in ps]
    raise ValueError(f"{root}: {len(odd)} {what} of another size than the other {len(sizes[usual])} "
                     f"({usual[1]}x{usual[0]}, W x H): {_listing(odd, 5)}. Every frame needs the same "
                     "size: resize or remove the odd ones")


def invalid_pose_frames(cam_to_world, names) -> list[str]:
    """Names of the frames whose pose has non-finite entries (ScanNet exports hold such frames
    where tracking was lost)."""
    return [name for pose, name in zip(cam_to_world, names) if not np.all(np.isfinite(pose))]


class Sequence:
    """Frames of one posed sequence. `len(seq)`, `seq[i]` -> Frame (loaded on access).

    Poses and intrinsics are read and validated when the sequence is opened; frames whose pose
    has non-finite entries are left out with a warning naming them (an error when fewer than
    two frames remain, or with `strict`). Images and depth maps are read on access and checked against the
    sequence's image and depth sizes. `names` are the frames' own names (file numbers), so a
    left-out frame never renames the others.

    depth_scale: depth file values per metre; depth_invalid: raw values meaning "no depth";
    depth_intrinsics: [N, 3, 3], or "scaled" for depth registered to the image but stored at
    another resolution (K scaled to the depth size), or None (depth at the image's size).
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
        depth_scale: float = 1000.0,
        depth_intrinsics: np.ndarray | str | None = None,
        depth_invalid: tuple[int, ...] = (0,),
        strict: bool = False,
        check_files: bool = True,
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
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"{root}: depth scale must be a positive number of values per metre, "
                             f"got {depth_scale}")
        dropped = invalid_pose_frames(cam_to_world, names)
        if dropped:
            keep = [i for i, name in enumerate(names) if name not in set(dropped)]
            if len(keep) < 2 or strict:
                remain = "fewer than 2 frames remain" if len(keep) < 2 else "strict: every frame needs a pose"
                raise ValueError(f"{root}: {len(dropped)} of {n} frames have non-finite poses "
                                 f"({_listing(dropped)}); {remain}")
            warnings.warn(f"{root}: left out {len(dropped)} frame(s) with non-finite poses: "
                          f"{_listing(dropped)}", stacklevel=3)
            names = [names[i] for i in keep]
            image_paths = [image_paths[i] for i in keep]
            cam_to_world, intrinsics = np.asarray(cam_to_world)[keep], np.asarray(intrinsics)[keep]
            if depth_paths is not None:
                depth_paths = [depth_paths[i] for i in keep]
            if depth_intrinsics is not None and not isinstance(depth_intrinsics, str):
                depth_intrinsics = np.asarray(depth_intrinsics)[keep]
        self.dropped_frames = dropped
        self.root, self.format, self.names = Path(root), fmt, list(names)
        self.image_paths, self.depth_paths = list(image_paths), depth_paths
        self.depth_scale, self.depth_invalid = float(depth_scale), tuple(depth_invalid)
        self.cam_to_world = np.stack(
            [check_pose(p, f"{root} frame {name}") for p, name in zip(cam_to_world, names)]
        )
        self.intrinsics = np.stack(
            [check_intrinsics(k, f"{root} frame {name}") for k, name in zip(intrinsics, names)]
        )
        self.depth_intrinsics = depth_intrinsics if isinstance(depth_intrinsics, str) else None
        if self.depth_intrinsics not in (None, "scaled"):
            raise ValueError(f"{root}: depth_intrinsics must be K matrices, 'scaled' or None, "
                             f"got {depth_intrinsics!r}")
        if depth_intrinsics is not None and not isinstance(depth_intrinsics, str):
            self.depth_intrinsics = np.stack(
                [check_intrinsics(k, f"{root} depth of frame {name}")
                 for k, name in zip(depth_intrinsics, names)]
            )
        # Every header read now, so that a frame of another size is named before any work.
        self._image_size = check_sizes(root, self.image_paths, "image(s)") if check_files else None
        self._depth_size = (check_sizes(root, self.depth_paths, "depth map(s)")
                            if check_files and self.depth_paths is not None else None)

    # What the poses' translations are measured in: metres for every layout but a reconstruction
    # whose scale was never set (`jaxmvd.data.readers.read_colmap`).
    units = "metres"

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
            depth = read_depth(self.depth_paths[index], self.depth_scale, self.depth_invalid)
            self._depth_size = self._check_size(depth.shape, self._depth_size, self.depth_paths[index])
            depth_K = self._depth_K(index, image.shape[:2], depth.shape)
        return Frame(
            image=image, depth=depth, cam_to_world=self.cam_to_world[index].copy(),
            K=self.intrinsics[index].copy(), name=self.names[index],
            depth_K=None if depth_K is None else depth_K.copy(),
        )

    def _depth_K(self, index: int, image_hw, depth_hw) -> np.ndarray:
        """The depth map's intrinsics: its own, the image's K scaled to its size, or the image's."""
        K = self.intrinsics[index]
        if self.depth_intrinsics is None:
            if tuple(depth_hw) != tuple(image_hw):
                (dh, dw), (ih, iw) = depth_hw, image_hw
                raise ValueError(
                    f"depth {self.depth_paths[index]} is {dw}x{dh} but its image "
                    f"{self.image_paths[index].name} is {iw}x{ih} (W x H), and this "
                    f"{self.format} layout has one K. If the depth is registered to the colour "
                    f"image at another resolution, open it with depth_intrinsics='scaled' (CLI "
                    f"--depth-intrinsics scaled); if the depth camera differs, give its 3x3 K "
                    f"(depth_intrinsics=K, CLI --depth-intrinsics FILE); or resize the depth "
                    f"maps to the colour size with nearest-neighbour interpolation")
            return K
        if isinstance(self.depth_intrinsics, str):  # "scaled"
            (dh, dw), (ih, iw) = depth_hw, image_hw
            return scale_intrinsics(K, dw / iw, dh / ih)
        return self.depth_intrinsics[index]

    def with_overrides(self, *, intrinsics=None, pose_convention: str = "cam_to_world",
                       depth_scale: float | None = None, depth_intrinsics=None) -> Sequence:
        """The same frames with user-given intrinsics (3x3, for every frame), poses read as
        world-to-camera (inverted), another depth scale or other depth intrinsics."""
        if pose_convention not in POSE_CONVENTIONS:
            raise ValueError(f"pose convention must be one of {POSE_CONVENTIONS}, got {pose_convention!r}")
        n = len(self)
        poses = self.cam_to_world if pose_convention == "cam_to_world" else np.linalg.inv(self.cam_to_world)
        K = self.intrinsics if intrinsics is None else np.repeat(
            check_intrinsics(intrinsics, f"{self.root}: given intrinsics")[None], n, 0)
        if depth_intrinsics is None:
            depth_intrinsics = self.depth_intrinsics
        elif not isinstance(depth_intrinsics, str):
            depth_intrinsics = np.repeat(np.asarray(depth_intrinsics, np.float64)[None], n, 0)
        seq = Sequence(self.root, self.format, self.names, self.image_paths, poses, K, self.depth_paths,
                       self.depth_scale if depth_scale is None else depth_scale, depth_intrinsics,
                       self.depth_invalid, check_files=False)
        seq._image_size, seq._depth_size = self._image_size, self._depth_size  # (checked at open)
        seq.dropped_frames = self.dropped_frames  # left out when this sequence was opened
        seq.units = self.units
        return seq

    def rescaled(self, s: float) -> RescaledSequence:
        """This sequence in a world scaled by s (`RescaledSequence`)."""
        return RescaledSequence(self, s)

    def images_only(self) -> Sequence:
        """The same frames without depth maps: no depth file is ever opened (`images_only`)."""
        seq = Sequence(self.root, self.format, self.names, self.image_paths, self.cam_to_world,
                       self.intrinsics, None, check_files=False)
        seq._image_size = self._image_size
        seq.dropped_frames = self.dropped_frames
        seq.units = self.units
        return seq

    @staticmethod
    def _check_size(shape, expected, path):
        shape = tuple(shape)
        if expected is not None and shape != expected:
            raise ValueError(f"{path} is {shape[1]}x{shape[0]}, the sequence's others are "
                             f"{expected[1]}x{expected[0]} (W x H)")
        return shape

    def __repr__(self) -> str:
        return f"Sequence({str(self.root)!r}, format={self.format!r}, frames={len(self)})"


class RescaledSequence:
    """A sequence in a world scaled by s > 0: every camera translation and depth map times s,
    images and intrinsics unchanged. Metric scale is only a unit, so a scale-free pipeline must
    give s times the depth and sigma of the original (the tests and the scale study check it on
    real data). Wraps anything with the `Sequence` interface (`SyntheticSequence` too);
    attributes it does not change are the wrapped sequence's."""

    def __init__(self, seq, s: float):
        s = float(s)
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"a world scale must be a finite number > 0, got {s!r}")
        self.sequence, self.scale = seq, s
        self.cam_to_world = np.array(seq.cam_to_world, dtype=np.float64, copy=True)
        self.cam_to_world[:, :3, 3] *= s

    def __len__(self) -> int:
        return len(self.sequence)

    def __getattr__(self, name):  # root, names, intrinsics, format, has_depth, ...
        return getattr(self.sequence, name)

    def __getitem__(self, index: int) -> Frame:
        frame = self.sequence[index]
        pose = frame.cam_to_world.copy()
        pose[:3, 3] *= self.scale
        depth = None if frame.depth is None else (frame.depth * np.float32(self.scale)).astype(np.float32)
        return Frame(image=frame.image, depth=depth, cam_to_world=pose, K=frame.K, name=frame.name,
                     depth_K=frame.depth_K)

    def rescaled(self, s: float) -> RescaledSequence:
        return RescaledSequence(self.sequence, self.scale * float(s))

    def images_only(self) -> RescaledSequence:
        return RescaledSequence(images_only(self.sequence), self.scale)

    def __repr__(self) -> str:
        return f"RescaledSequence({self.sequence!r}, s={self.scale:g})"


class _WithoutDepth:
    """A sequence-like object whose frames carry no depth (for sequences that make their depth
    in memory, e.g. `SyntheticSequence`, rather than read it from files)."""

    has_depth = False

    def __init__(self, seq):
        self.sequence = seq

    def __len__(self) -> int:
        return len(self.sequence)

    def __getattr__(self, name):
        return getattr(self.sequence, name)

    def __getitem__(self, index: int) -> Frame:
        frame = self.sequence[index]
        return Frame(image=frame.image, depth=None, cam_to_world=frame.cam_to_world, K=frame.K,
                     name=frame.name)


def images_only(seq):
    """`seq` with its images and poses only: what self-supervised adaptation may see. A `Sequence`
    (or a rescaled one) never opens a depth file; anything else has its frames' depth dropped."""
    if hasattr(seq, "images_only"):
        return seq.images_only()
    return _WithoutDepth(seq)
