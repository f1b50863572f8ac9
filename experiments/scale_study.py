"""Scale equivariance, measured: checkpoints on sequences rescaled by s (depth and translations).

    python experiments/scale_study.py --checkpoint "scale-free default=runs/default,runs/default_s1" \\
        --checkpoint "metric default=runs/metric_default" --workdir runs/scale_study

Every checkpoint (a label's comma-separated WORKDIRs are seeds of one recipe, averaged) is
scored on each target range (default: the embedded sample's held-out frames 150-199 and 7-Scenes
RedKitchen 400-499) rescaled by every s, with its own triangulation, gate and sigma. Writes
WORKDIR/scale_study.json, scale_study.md (tables, and the targets of the label given by
--check) and scale_study.png (metric against s). See jaxmvd.studies.scale.

    python experiments/scale_study.py --merge A/scale_study.json B/scale_study.json \
        --checkpoint "scale-free default=seed 0,seed 1" --workdir runs/scale_study

combines studies run apart (e.g. one seed while the next trains): each --checkpoint then names
LABEL=the labels of the merged studies whose checkpoints it averages.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    from jaxmvd.data.dataset import parse_sources
    from jaxmvd.studies.scale import SCALES, check_targets, markdown, merge_sweeps, plot, scale_sweep

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", action="append", required=True, metavar="LABEL=WORKDIR[,WORKDIR...]")
    p.add_argument("--targets", default="embedded:150:200,7scenes_redkitchen:400:500")
    p.add_argument("--scales", type=float, nargs="+", default=list(SCALES))
    p.add_argument("--check", default=None, help="the label whose targets are checked (default: the first)")
    p.add_argument("--workdir", type=Path, default=Path("runs/scale_study"))
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--merge", type=Path, nargs="+", default=None, metavar="JSON",
                   help="combine these studies' rows instead of running checkpoints")
    args = p.parse_args(argv)
    groups = {}
    for spec in args.checkpoint:
        label, sep, dirs = spec.partition("=")
        if not sep or not dirs:
            raise SystemExit(f"error: --checkpoint wants LABEL=WORKDIR[,WORKDIR...], got {spec!r}")
        groups[label] = [Path(d) for d in dirs.split(",")]
    args.workdir.mkdir(parents=True, exist_ok=True)
    if args.merge:
        studies = [json.loads(path.read_text()) for path in args.merge]
        labels = {k: [str(v) for v in vs] for k, vs in groups.items()}
        sweep = merge_sweeps([x["sweep"] for x in studies], labels)
        dirs = {label: wd for x in studies for label, wd in x["checkpoints"].items()}
        groups = {k: [Path(d) for label in v for d in dirs[str(label)]] for k, v in groups.items()}
    else:
        sweep = scale_sweep(groups, parse_sources(args.targets), tuple(args.scales),
                            progress=not args.no_progress)
    checks = check_targets(sweep, args.check or next(iter(groups)))
    (args.workdir / "scale_study.json").write_text(json.dumps(
        {"checkpoints": {k: [str(d) for d in v] for k, v in groups.items()}, "sweep": sweep,
         "targets": checks}, indent=2) + "\n")
    report = markdown(sweep, checks)
    (args.workdir / "scale_study.md").write_text(report + "\n")
    plot(sweep, args.workdir / "scale_study.png")
    print(report)
    print(f"wrote {args.workdir}/scale_study.json, .md, .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
