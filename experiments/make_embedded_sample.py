"""Rebuild the embedded sample from ../shared/data/hololens_dvmvs (MIT): every frame at 240x320.

    python experiments/make_embedded_sample.py

Colour: area-resized, JPEG quality 92; depth: nearest lookup into the resized image camera
(`jaxmvd.data.sample.prepare_frame`), uint16 millimetres PNG (0 = invalid); K.txt at 240x320
(half-pixel rule); poses.txt copied row for row. About 12 MB for the 200 frames.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from jaxmvd.data import EMBEDDED_SAMPLE, open_sequence
from jaxmvd.data.sample import prepare_frame

SOURCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "hololens_dvmvs"
SIZE = (240, 320)


def main() -> None:
    seq = open_sequence(SOURCE, "dvmvs")
    out = EMBEDDED_SAMPLE
    for sub in ("images", "depth"):
        shutil.rmtree(out / sub, ignore_errors=True)
        (out / sub).mkdir(parents=True)
    K = None
    for i in range(len(seq)):
        frame = seq[i]
        image, K, depth = prepare_frame(frame, SIZE)
        stem = Path(frame.name).stem
        bgr = np.clip(np.round(image), 0, 255).astype(np.uint8)[..., ::-1]
        cv2.imwrite(str(out / "images" / f"{stem}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])
        mm = np.round(depth * 1000.0).astype(np.uint16)
        cv2.imwrite(str(out / "depth" / f"{stem}.png"), mm, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    np.savetxt(out / "K.txt", K, fmt="%.9f")
    shutil.copy(SOURCE / "poses.txt", out / "poses.txt")
    print(f"wrote {len(seq)} frames at {SIZE[0]}x{SIZE[1]} to {out}")


if __name__ == "__main__":
    main()
