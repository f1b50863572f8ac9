"""Surface normals for the DRN's normal encoder, from each source DESIGN names:

- "image": precomputed normal images, FrameNet-encoded as the reference's (n = 1 - p / 127.5,
  then L2-normalised, REFERENCE §2.1);
- "depth": normals of a depth map (`jaxmvd.geometry.normals_from_depth`; zero where undefined);
- "network": the small learned RGB -> normal network (`jaxmvd.models.normal_net`).

All return float32 [..., H, W, 3] in the camera frame of the image they go with.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np

SOURCES = ("image", "depth", "network")


def decode_normal_image(pixels: np.ndarray) -> np.ndarray:
    """uint8 RGB [H, W, 3] -> unit normals n = 1 - p / 127.5, L2-normalised with eps 1e-12."""
    n = 1.0 - np.asarray(pixels, np.float32) / 127.5
    return (n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


def encode_normal_image(normals: np.ndarray) -> np.ndarray:
    """Inverse of `decode_normal_image` (to 8 bits): p = round(127.5 (1 - n))."""
    return np.clip(np.round(127.5 * (1.0 - np.asarray(normals))), 0, 255).astype(np.uint8)


def read_normal_image(path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode a precomputed normal PNG (RGB order); `size` (H, W) resizes by nearest first."""
    path = Path(path)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read normal image {path}")
    rgb = bgr[..., ::-1]
    if size is not None and rgb.shape[:2] != tuple(size):
        rgb = cv2.resize(np.ascontiguousarray(rgb), (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
    return decode_normal_image(rgb)


def write_normal_image(path, normals: np.ndarray) -> None:
    if not cv2.imwrite(str(path), encode_normal_image(normals)[..., ::-1]):
        raise OSError(f"cannot write normal image {path}")


def surface_normals(source: str, *, image=None, depth=None, K=None, path=None, network=None):
    """Normals from one source.

    source="image": `path` to a normal PNG (resized to `image`'s size when given).
    source="depth": `depth` [..., H, W] (metres, 0 invalid) and its intrinsics `K` [..., 3, 3].
    source="network": `image` [B, H, W, 3] in [0, 1] and `network` = (model, variables), e.g.
    from `jaxmvd.train.normals.train_normal_net`.
    """
    if source == "image":
        if path is None:
            raise ValueError("source='image' needs the path of a normal image")
        size = None if image is None else np.shape(image)[-3:-1]
        return jnp.asarray(read_normal_image(path, size))
    if source == "depth":
        if depth is None or K is None:
            raise ValueError("source='depth' needs depth and K")
        from jaxmvd.geometry import normals_from_depth

        return normals_from_depth(jnp.asarray(depth, jnp.float32), jnp.asarray(K, jnp.float32))
    if source == "network":
        if image is None or network is None:
            raise ValueError("source='network' needs image and network=(model, variables)")
        model, variables = network
        return model.apply(variables, jnp.asarray(image, jnp.float32))
    raise ValueError(f"unknown normal source {source!r}; expected one of {SOURCES}")
