"""Compare the IRM gradient variants: train each alike, evaluate on the same held-out frames.

    python experiments/compare_irm.py                           # configs/compare_irm.py
    python experiments/compare_irm.py --config smoke --workdir runs/compare_smoke
    python experiments/compare_irm.py --config.compare.seeds="(0, 1, 2)" --config.optim.steps=1000

Writes WORKDIR/compare_irm.md (tables), compare_irm.json ({variant: {K: {metric: value}}},
metric names of `depth_metrics` plus ause, train_step_s, peak_mib, inference_s; means over
seeds, with "spread" = their standard deviation) and the plots compare_irm_*.png. Every run
lives in WORKDIR/runs/VARIANT_K*_seed*; re-running skips finished runs and resumes a killed one.
A config without a `compare` section (e.g. smoke) compares every variant at its K with 1 seed.
Runs go `compare.jobs` at a time in their own processes (default 2 on a CPU host: most of a
small run is single-threaded XLA compiling; a config without a compare section, one more than
cores). The smoke comparison skips the costs (--costs adds them): each of its six variants
compiles its own train step and evaluation.
The comparison itself is `jaxmvd.studies.irm_comparison.run_comparison`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from experiments.train import CONFIGS, _resolve_config_argument


def main(argv) -> None:
    del argv
    from absl import logging

    logging.set_verbosity(logging.WARNING)
    from jaxmvd.studies.irm_comparison import compare_section, run_comparison

    config = _CONFIG.value.to_dict()
    workdir = Path(_WORKDIR.value or f"runs/{config.get('name', 'compare')}_compare_irm")
    workdir.mkdir(parents=True, exist_ok=True)
    compare = compare_section(config)
    (workdir / "compare_config.json").write_text(json.dumps({**config, "compare": compare}, indent=2,
                                                            default=list) + "\n")
    run_comparison(workdir, config, compare, with_costs=_COSTS.value)


if __name__ == "__main__":
    from absl import app, flags
    from ml_collections import config_flags

    _CONFIG = config_flags.DEFINE_config_file("config", str(CONFIGS / "compare_irm.py"),
                                              "config name or file")
    _WORKDIR = flags.DEFINE_string("workdir", None, "work directory (default runs/NAME_compare_irm)")
    _COSTS = flags.DEFINE_bool("costs", None, "measure train-step time, memory and inference time "
                               "(default: yes, except for a config without a compare section, e.g. smoke)")
    sys.argv = _resolve_config_argument(sys.argv)
    app.run(main)
