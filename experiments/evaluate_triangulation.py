"""Triangulation-only depth on real sequences: GT-induced flow (upper bound) and OpenCV DIS.

    python experiments/evaluate_triangulation.py              # the embedded HoloLens sample
    python experiments/evaluate_triangulation.py --shared     # HoloLens + 7-Scenes in ../shared/data

Prints the paper's Table I metrics with the protocol, coverage and the Spearman correlation of
each confidence score with the absolute error; writes the table (markdown) and an example
figure to --out. About 1 min for the embedded sample, 4 min with --shared, on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.sequences import SEQUENCES  # noqa: E402
from jaxmvd.data import open_sequence  # noqa: E402
from jaxmvd.evaluation import evaluate_triangulation, spread_keyframes  # noqa: E402
from jaxmvd.evaluation.report import triangulation_figure, triangulation_table  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--shared", action="store_true", help="evaluate ../shared/data sequences")
    parser.add_argument("--keyframes", type=int, default=12, help="keyframes per sequence")
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    parser.add_argument("--out", type=Path, default=Path("outputs/triangulation"))
    args = parser.parse_args()

    names = ["hololens_dvmvs", "7scenes_redkitchen"] if args.shared else ["embedded"]
    rows, example = [], None
    for name in names:
        path, offsets = SEQUENCES[name]
        seq = open_sequence(path)
        margin = max(abs(o) for o in offsets)
        keyframes = spread_keyframes(len(seq), args.keyframes, margin)
        for policy in ("fixed", "adaptive"):
            for source in ("gt", "dis"):
                result = evaluate_triangulation(seq, keyframes, policy, source, tuple(args.size), offsets)
                rows.append((name, policy, source, offsets, result.summary()))
                if policy == "fixed":
                    example = example or {}
                    example.setdefault(name, {})[source] = result
    table = triangulation_table(rows, tuple(args.size))
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(table + "\n")
    for name, results in example.items():
        figure = triangulation_figure(results, args.out / f"{name}_example.png")
        print(f"figure: {figure}")


if __name__ == "__main__":
    main()
