"""`jaxmvd poses` cost per 640x480 frame on this machine: 7-Scenes RedKitchen's colour frames.

    python benchmarks/poses.py [--frames 0:500] [--repeats 1] [--json out.json]

The frames' images only (symlinked into a temporary folder), the colour camera's K given; wall
seconds of the whole pose step (features, matching, mapping) per frame, and of each stage, the
median over `--repeats` runs; the registration rate beside them. Needs pycolmap and the shared
RedKitchen sequence.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxmvd.data.catalog import open_named  # noqa: E402
from jaxmvd.sfm import PosesSettings, reconstruct_sequence  # noqa: E402
from jaxmvd.studies.sfm import images_only_folder  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", default="0:500", help="START:STOP of RedKitchen's frames")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    warnings.filterwarnings("ignore", category=UserWarning)
    seq, _ = open_named("7scenes_redkitchen")
    start, stop = (int(x) for x in args.frames.split(":"))
    K = seq.intrinsics[0]
    runs = []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as work:
            names = images_only_folder(seq, Path(work) / "src", range(start, stop))
            record = reconstruct_sequence(Path(work) / "src", Path(work) / "seq",
                                          PosesSettings(intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2])),
                                          log=lambda *a: None)
            runs.append({"s_per_frame": record["seconds"]["total"] / len(names),
                         **{f"{k}_s": v for k, v in record["seconds"].items()},
                         "registration_rate": record["registration_rate"]})
    out = {"frames": stop - start, "image_size": [480, 640], "runs": runs,
           "s_per_frame_median": statistics.median(r["s_per_frame"] for r in runs)}
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
