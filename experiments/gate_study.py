"""Post-hoc gates between the triangulated and the refined depth of a trained transfer run.

    python experiments/gate_study.py runs/transfer/transfer_hololens_seed0 --config transfer_hololens \
        --out runs/transfer/gates_hololens.json

Scores every gate of `jaxmvd.studies.gates` over its grid on the config's calibration frames, its
held-out frames and its `transfer.targets`, and the learned soft gates fitted on the calibration
frames and, with `--synthetic DATA`, on synthetic scenes (e.g. `dataset:SYN:val,dataset:SYN:test`
of `jaxmvd synth`) and on both (each weighing the same); prints the table and writes it as JSON.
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
    parser.add_argument("--synthetic", default="", help="a data list of synthetic scenes to fit "
                        "learned gates on too (scored as the split 'synthetic')")
    parser.add_argument("--out", type=Path, help="write the report here (JSON)")
    args = parser.parse_args()

    from jaxmvd.inference.load import load_members
    from jaxmvd.studies.gates import collect_run, format_report, learned_study, study

    config = importlib.import_module(f"experiments.configs.{args.config}").get_config().to_dict()
    # The network's own depth and sigma: no gate, no triangulation term (the gates are the study's).
    (member,) = load_members([args.workdir], keep_triangulation=0.0)
    member = dataclasses.replace(member, triangulation_error_weight=0.0)
    collected = collect_run(member, config, {"synthetic": args.synthetic} if args.synthetic else None)
    report = study(collected)
    report["_learned_fits"] = {}
    fit_sets = [("calibrate",)]
    if args.synthetic:
        fit_sets += [("synthetic",), ("calibrate", "synthetic")]
    for fit_on in fit_sets:
        rows, fits = learned_study(collected, fit_on)
        for split, r in rows.items():
            report[split].update(r)
        report["_learned_fits"]["+".join(fit_on)] = fits
    print(format_report(report))
    if args.out:
        args.out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
