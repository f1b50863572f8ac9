"""Leave one source out: how the refinement and its sigma do on sources they never saw.

    python experiments/transfer.py                          # HoloLens -> 7-Scenes and back, seed 0
    python experiments/transfer.py --sources transfer_hololens transfer_7scenes --seeds 0 1 \\
        --set model.depth_scale=median --workdir runs/transfer_median

Each source (experiments/configs/transfer_*.py) trains its run in WORKDIR/SOURCE_seedS (resumed
when killed, reused when finished), fits sigma's post-hoc scale on its calibration frames, and
is scored on its own held-out frames and on its `transfer.targets`. Writes WORKDIR/transfer.md
(the tables) and transfer.json ({source: {pair: {"mean", "spread", "seeds"}}}). `--set KEY=VALUE`
(repeatable) overrides a config entry of every source, e.g. a lever under study. Each source
at the default recipe takes about 8 minutes of this project's 2-core CPU per seed.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SOURCES = ("transfer_hololens", "transfer_7scenes")


def _override(config: dict, assignment: str) -> None:
    key, sep, value = assignment.partition("=")
    if not sep:
        raise SystemExit(f"error: --set wants KEY=VALUE, got {assignment!r}")
    *path, last = key.split(".")
    node = config
    for part in path:
        node = node.setdefault(part, {})
    try:
        node[last] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
        node[last] = value  # a plain string


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sources", nargs="+", default=list(SOURCES),
                        help="config names (experiments/configs)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config entry of every source (repeatable)")
    parser.add_argument("--workdir", type=Path, default=Path("runs/transfer"))
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()

    import importlib

    from absl import logging

    logging.set_verbosity(logging.WARNING)
    from jaxmvd.studies.transfer import aggregate, format_table, run_source

    args.workdir.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in args.sources:
        config = importlib.import_module(f"experiments.configs.{name}").get_config().to_dict()
        for assignment in args.set:
            _override(config, assignment)
        per_seed = {seed: run_source(args.workdir / f"{name}_seed{seed}", config, seed, not args.no_progress)
                    for seed in args.seeds}
        results[name] = aggregate(per_seed)
        (args.workdir / "transfer.json").write_text(json.dumps(results, indent=2) + "\n")
    table = format_table(results)
    overrides = f" with {', '.join(args.set)}" if args.set else ""
    (args.workdir / "transfer.md").write_text(f"Seeds {args.seeds}{overrides}.\n\n{table}\n")
    print(table)
    print(f"wrote {args.workdir / 'transfer.md'} and transfer.json")


if __name__ == "__main__":
    main()
