"""The frames a reconstruction starts from: a folder of images, or a video read with OpenCV, with
every N-th frame or those the camera moved enough between (`choose_moving`), so that a 30 Hz
video does not give 30 nearly identical frames a second."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")
# choose_moving: a frame is kept when the median optical-flow displacement from the last kept one
# is at least this share of the image width (at 640 px wide: 12.8 px), measured at MOTION_WIDTH.
MIN_MOTION = 0.02
MOTION_WIDTH = 160


def _natural(path: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def image_files(folder: Path) -> list[Path]:
    """The images of a folder (not its subfolders), in natural name order."""
    return sorted((p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                  key=_natural)


def is_video(path: Path) -> bool:
    return Path(path).is_file() and Path(path).suffix.lower() in VIDEO_SUFFIXES


def video_frames(path: Path) -> Iterator[tuple[int, np.ndarray]]:
    """(index, RGB uint8 frame) of a video, every frame; a ValueError naming the file when OpenCV
    cannot open or decode it."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise ValueError(f"cannot open the video {path} (OpenCV's backends could not read it: another "
                         "codec? Extract its frames into a folder with ffmpeg and give the folder)")
    try:
        index = 0
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            yield index, bgr[:, :, ::-1].copy()
            index += 1
        if index == 0:
            raise ValueError(f"the video {path} opened but no frame could be decoded")
    finally:
        capture.release()


def _small_grey(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    size = (MOTION_WIDTH, max(1, round(h * MOTION_WIDTH / w)))
    return cv2.cvtColor(cv2.resize(image, size, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)


def motion(a: np.ndarray, b: np.ndarray) -> float:
    """Median optical-flow displacement from image a to b (DIS, at MOTION_WIDTH wide), as a share
    of the width."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    flow = dis.calc(_small_grey(a), _small_grey(b), None)
    return float(np.median(np.linalg.norm(flow, axis=-1)) / MOTION_WIDTH)


def choose_moving(frames, min_motion: float = MIN_MOTION) -> tuple[list[int], float]:
    """(indices kept, largest motion seen): the first frame, then each frame whose `motion` from
    the last kept one is at least `min_motion`. `frames` yields (index, RGB image)."""
    kept, last, largest = [], None, 0.0
    for index, image in frames:
        if last is None:
            kept.append(index)
            last = image
            continue
        m = motion(last, image)
        largest = max(largest, m)
        if m >= min_motion:
            kept.append(index)
            last = image
    return kept, largest
