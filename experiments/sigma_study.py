"""Post-hoc sigma models of a trained transfer run: sigma alone, or with the triangulation's own
error estimate, fitted on the training source and scored on sources never seen.

    python experiments/sigma_study.py runs/transfer/transfer_hololens_seed0 --config transfer_hololens \\
        --out runs/transfer/sigma_hololens.json

Fits every model of `jaxmvd.studies.sigma_models` on the config's calibration frames, scores it
on its held-out frames and its `transfer.targets` (on the depth of the checkpoint's gate, or
`--keep-triangulation`); prints the table and writes it as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("workdir", type=Path, help="a finished run (its checkpoint)")
    parser.add_argument("--config", required=True, help="the run's config (experiments/configs)")
    parser.add_argument("--keep-triangulation", type=float, default=None, metavar="TAU",
                        help="the gate (default: the checkpoint's own)")
    parser.add_argument("--out", type=Path, help="write the report here (JSON)")
    args = parser.parse_args()

    from jaxmvd.inference.load import load_members
    from jaxmvd.studies.gates import collect_run
    from jaxmvd.studies.sigma_models import format_report, study

    config = importlib.import_module(f"experiments.configs.{args.config}").get_config().to_dict()
    # The network's raw sigma on the gated depth (as the pipeline makes it: the gate, then sigma
    # in metres), without the checkpoint's triangulation term: the study adds its own.
    (member,) = load_members([args.workdir], calibrated=False, keep_triangulation=args.keep_triangulation)
    member = dataclasses.replace(member, triangulation_error_weight=0.0)
    report = study(collect_run(member, config), member.triangulation_gate)
    print(format_report(report))
    if args.out:
        args.out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
