"""Turn (sequence, keyframe, neighbours, working size) into one model-ready sample.

A sample is a plain dict of NumPy arrays (V = number of neighbour views):

| key           | shape            | dtype   | meaning                                             |
| ------------- | ---------------- | ------- | --------------------------------------------------- |
| images        | [V+1, H, W, 3]   | float32 | RGB in [0, 255]; index 0 is the keyframe            |
| K             | [3, 3]           | float32 | intrinsics at the working size (shared by all views) |
| rel_poses     | [V, 4, 4]        | float32 | T_{k<-ref} = inv(T_k) T_ref                         |
| gt_depth      | [H, W]           | float32 | keyframe GT depth, metres, 0 = invalid              |
| gt_valid      | [H, W]           | bool    | gt_depth > 0                                        |
| cam_to_world  | [V+1, 4, 4]      | float64 | the frames' poses                                   |
| frame_indices | [V+1]            | int64   | keyframe then neighbours, indices into the sequence |
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceABC

import cv2
import numpy as np

from jaxmvd.data.reprojection import photometric
from jaxmvd.data.sequence import Frame, Sequence
from jaxmvd.geometry.camera import scale_intrinsics
from jaxmvd.geometry.host import pixel_rays

SAMPLE_KEYS = ("images", "K", "rel_poses", "gt_depth", "gt_valid", "cam_to_world", "frame_indices")


def resize_image(image: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """Resize uint8 RGB to size = (H, W) with area averaging (anti-aliased, like PIL's default
    downscaling); returns (float32 image in [0, 255], K at the new size)."""
    height, width = size
    h0, w0 = image.shape[:2]
    interp = cv2.INTER_AREA if (height <= h0 and width <= w0) else cv2.INTER_LINEAR
    resized = cv2.resize(image, (width, height), interpolation=interp)
    return resized.astype(np.float32), scale_intrinsics(K, width / w0, height / h0)


def depth_to_camera(depth: np.ndarray, depth_K: np.ndarray, K: np.ndarray, size) -> np.ndarray:
    """Resample a depth map into the image camera K at size (H, W) by nearest lookup.

    The depth camera shares the image camera's centre and axes (registered depth, or ScanNet's
    identity extrinsics), so z is unchanged and pixel (u, v) reads the depth pixel nearest to
    depth_K K^-1 [u, v, 1]. With equal cameras this is nearest resizing; pixels that fall
    outside the depth map get 0 (invalid).
    """
    height, width = size
    src = pixel_rays(K, height, width) @ np.asarray(depth_K, np.float64).T
    su = np.floor(src[..., 0] / src[..., 2] + 0.5).astype(np.int64)
    sv = np.floor(src[..., 1] / src[..., 2] + 0.5).astype(np.int64)
    inside = (su >= 0) & (su < depth.shape[1]) & (sv >= 0) & (sv < depth.shape[0])
    out = np.zeros((height, width), np.float32)
    out[inside] = depth[sv[inside], su[inside]]
    return out


SIZE_MULTIPLE = 16  # the DRN's encoder halves the size four times (RAFT needs 8)


def check_working_size(size, image_size, where: str = "") -> tuple[int, int]:
    """(H, W) of a working size, or a ValueError saying why not: both sides positive multiples of
    SIZE_MULTIPLE, and no larger than the images (H, W) `image_size` (upsampling adds no
    detail, only memory and time)."""
    height, width = (int(v) for v in size)
    where = f"{where}: " if where else ""
    if height <= 0 or width <= 0 or height % SIZE_MULTIPLE or width % SIZE_MULTIPLE:
        fit = "x".join(str(max(SIZE_MULTIPLE, v // SIZE_MULTIPLE * SIZE_MULTIPLE)) for v in (height, width))
        raise ValueError(f"{where}working size {height}x{width} (H x W): both sides must be positive "
                         f"multiples of {SIZE_MULTIPLE} (the networks' strides), e.g. {fit}")
    ih, iw = image_size
    if height > ih or width > iw:
        factor = max(height / ih, width / iw)
        raise ValueError(f"{where}working size {height}x{width} (H x W) is larger than the {ih}x{iw} "
                         f"images: it would upsample them {factor:.2g}x, adding memory and time but no "
                         f"detail; use at most {ih // SIZE_MULTIPLE * SIZE_MULTIPLE} "
                         f"{iw // SIZE_MULTIPLE * SIZE_MULTIPLE}")
    return height, width


def prepare_frame(frame: Frame, size) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(image float32 [H, W, 3] in [0, 255], K at size, depth [H, W] or None) of one frame."""
    image, K = resize_image(frame.image, frame.K, size)
    depth = None
    if frame.depth is not None:
        depth = depth_to_camera(frame.depth, frame.depth_K, K, size)
    return image, K, depth


def build_sample(
    seq: Sequence, ref: int, neighbours: SequenceABC[int], size: tuple[int, int] = (240, 320)
) -> dict[str, np.ndarray]:
    """The sample dict (see module docstring) of keyframe `ref` with views `neighbours`."""
    neighbours = [int(i) for i in neighbours]
    if not neighbours:
        raise ValueError(f"{seq.root} keyframe {ref}: no neighbour frames selected")
    if ref in neighbours:
        raise ValueError(f"{seq.root} keyframe {ref} is among its own neighbours {neighbours}")
    indices = [int(ref)] + neighbours
    frames = [seq[i] for i in indices]
    prepared = [prepare_frame(f, size) for f in frames]
    K = prepared[0][1]
    for frame, (_, k_view, _) in zip(frames[1:], prepared[1:]):
        if not np.allclose(k_view, K, rtol=1e-6, atol=1e-6):
            raise ValueError(f"{seq.root}: frame {frame.name} has other intrinsics than keyframe "
                             f"{frames[0].name}; triangulation needs one camera")
    cam_to_world = np.stack([f.cam_to_world for f in frames])
    rel = np.linalg.inv(cam_to_world[1:]) @ cam_to_world[0]
    depth = prepared[0][2]
    if depth is None:
        depth = np.zeros(size, np.float32)
    return {
        "images": np.stack([p[0] for p in prepared]),
        "K": K.astype(np.float32),
        "rel_poses": rel.astype(np.float32),
        "gt_depth": depth,
        "gt_valid": depth > 0,
        "cam_to_world": cam_to_world,
        "frame_indices": np.asarray(indices, np.int64),
    }


def photometric_error(sample: dict, view: int = 0, invert_pose: bool = False) -> float:
    """Mean |RGB| error of warping neighbour `view` into the keyframe with GT depth and pose.

    A sanity check of a pose convention: the right poses give a clearly lower error than the
    same poses inverted (`invert_pose=True`, i.e. read as world-to-camera).
    """
    cam = sample["cam_to_world"]
    if invert_pose:
        cam = np.linalg.inv(cam)
    rel = np.linalg.inv(cam[1 + view]) @ cam[0]
    return photometric(sample["images"][0], sample["images"][1 + view], sample["gt_depth"].astype(np.float64),
                       sample["K"].astype(np.float64), rel)
