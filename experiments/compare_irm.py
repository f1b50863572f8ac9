"""Compare the IRM gradient variants: train each alike, evaluate on the same held-out frames.

    python experiments/compare_irm.py                           # configs/compare_irm.py
    python experiments/compare_irm.py --config smoke --workdir runs/compare_smoke
    python experiments/compare_irm.py --config.compare.seeds="(0, 1, 2)" --config.optim.steps=1000

Writes WORKDIR/compare_irm.md (tables), compare_irm.json ({variant: {K: {metric: value}}},
metric names of `depth_metrics` plus ause, train_step_s, peak_mib, inference_s; means over
seeds, with "spread" = their standard deviation) and the plots compare_irm_*.png. Every run
lives in WORKDIR/runs/VARIANT_K*_seed*; re-running skips finished runs and resumes a killed one.
A config without a `compare` section (e.g. smoke) compares every variant at its K with 1 seed.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from experiments.train import CONFIGS, _resolve_config_argument

VARIANTS = ("surrogate", "grad", "grad_fo", "solver", "solver_implicit", "none")


def _compare_section(config: dict) -> dict:
    compare = config.pop("compare", None)
    if compare is None:  # e.g. smoke: every variant once, at the config's K
        k = config["model"]["iterations"]
        compare = dict(variants=VARIANTS, ks=(k,), extra_ks={}, seeds=(config.get("seed", 0),),
                       timing_ks=(k,), remat=(False,), timing_repeats=1, gradient_batches=2)
    return compare


def main(argv) -> None:
    del argv
    import jax
    import numpy as np
    from absl import logging

    logging.set_verbosity(logging.WARNING)
    from jaxmvd.evaluation import irm_comparison as cmp
    from jaxmvd.train.data import DRNBatches
    from jaxmvd.train.experiment import load_trained, training_examples
    from jaxmvd.train.settings import settings_from_dict

    config = _CONFIG.value.to_dict()
    name = config.get("name", "compare")
    workdir = Path(_WORKDIR.value or f"runs/{name}_compare_irm")
    workdir.mkdir(parents=True, exist_ok=True)
    compare = _compare_section(config)
    (workdir / "compare_config.json").write_text(json.dumps({**config, "compare": compare}, indent=2,
                                                            default=list) + "\n")
    t_start = time.perf_counter()
    pairs = cmp.runs_of(compare)
    print(f"{len(pairs)} (variant, K) pairs x {len(compare['seeds'])} seed(s) -> {workdir}", flush=True)
    runs = []
    for seed in compare["seeds"]:
        for variant, k in pairs:
            runs.append(cmp.train_and_evaluate(workdir, config, variant, k, seed,
                                               checkpoints=compare.get("checkpoint_curve", False)))
    table = cmp.aggregate(runs)

    # Costs and gradients on training batches of the same data.
    settings = settings_from_dict({**config, "data": {**config["data"], "eval": ""}})
    examples = training_examples(settings.data.train, settings.data, workdir / "cache", progress=False)
    batches = DRNBatches(examples, settings.optim.batch_size, 0, False)
    width = config["model"]["width"]
    # Costs and gradients are cached in WORKDIR like the runs: a re-run measures only what is missing.
    costs_file, gradients_file = workdir / "costs.json", workdir / "gradients.json"
    cached = json.loads(costs_file.read_text()) if costs_file.is_file() else {}
    costs = {}
    for variant in compare["variants"] if _COSTS.value else ():
        ks = (0,) if variant == "none" else (
            compare["timing_ks"] if variant in ("surrogate", "grad") else tuple(compare["ks"]))
        for k in ks:
            for remat in ([False] if variant == "none" else compare["remat"]):
                key = f"{variant}_K{k}_{'remat' if remat else 'plain'}"
                if key in cached:
                    c = {m: cached[key][m] for m in cmp.COST_METRICS}
                else:
                    c = cmp.measure_costs(variant, k, batches(0), width, remat, compare["timing_repeats"])
                    print(f"cost {variant} K={k} remat={remat}: {c}", flush=True)
                costs[key] = {"variant": variant, "K": k, "remat": remat, **c}
                costs_file.write_text(json.dumps({**cached, **costs}, indent=2) + "\n")
                entry = table.get(variant, {}).get(str(k))
                if entry is not None and not remat:
                    entry.update(c)
    gradients = json.loads(gradients_file.read_text()) if gradients_file.is_file() else []
    if not gradients:
        grad_batches = [batches(i) for i in range(compare["gradient_batches"])]
        k0 = compare["ks"][0]
        for a, b in (("grad", "grad_fo"), ("solver", "solver_implicit")):
            if a in compare["variants"] and b in compare["variants"]:
                _, variables, _, _ = load_trained(workdir / "runs" / f"{a}_K{k0}_seed{compare['seeds'][0]}")
                gradients.append(cmp.gradient_agreement(variables, a, b, k0, width, grad_batches))
        gradients_file.write_text(json.dumps(gradients, indent=2, default=float) + "\n")
    elapsed = time.perf_counter() - t_start
    header = (f"IRM variants: {width} DRN at {config['data']['size'][0]}x{config['data']['size'][1]}, "
              f"{config['optim']['steps']} steps of batch {config['optim']['batch_size']}, "
              f"train {config['data']['train']}, held-out {config['data']['eval']}, seeds "
              f"{list(compare['seeds'])}, {jax.device_count()} device(s); this invocation "
              f"{elapsed / 60:.1f} min. Mean ± standard deviation over seeds.")
    report = cmp.markdown(table, costs, gradients, header)
    (workdir / "compare_irm.md").write_text(report)
    (workdir / "compare_irm.json").write_text(json.dumps(
        {**table, "_costs": costs, "_gradients": gradients}, indent=2, default=float) + "\n")
    figures = cmp.plots(table, costs, gradients, workdir)
    print(report)
    print(f"wrote {workdir}/compare_irm.md, compare_irm.json and {len(figures)} plots")
    del np


if __name__ == "__main__":
    from absl import app, flags
    from ml_collections import config_flags

    _CONFIG = config_flags.DEFINE_config_file("config", str(CONFIGS / "compare_irm.py"),
                                              "config name or file")
    _WORKDIR = flags.DEFINE_string("workdir", None, "work directory (default runs/NAME_compare_irm)")
    _COSTS = flags.DEFINE_bool("costs", True, "measure train-step time, memory and inference time")
    sys.argv = _resolve_config_argument(sys.argv)
    app.run(main)
