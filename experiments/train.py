"""Train the pipeline and evaluate it on held-out frames (the main job).

    python experiments/train.py                                   # default config, runs/default
    python experiments/train.py --config smoke --workdir runs/smoke
    python experiments/train.py --config=experiments/configs/shared.py --config.optim.steps=100

--config takes a name in experiments/configs/ or a path; --config.KEY=VALUE overrides any entry.
Re-running the same command on the same --workdir resumes from its last checkpoint. Multi-host:
set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID (jax.distributed.initialize
reads them); each process then reads its own share of every global batch.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

CONFIGS = Path(__file__).resolve().parent / "configs"


def _resolve_config_argument(argv: list[str]) -> list[str]:
    """--config NAME / --config=NAME -> the path of experiments/configs/NAME.py."""
    out, i = [], 0
    while i < len(argv):
        arg = argv[i]
        value = None
        if arg == "--config" and i + 1 < len(argv):
            value, i = argv[i + 1], i + 1
        elif arg.startswith("--config="):
            value = arg.split("=", 1)[1]
        if value is not None:
            path = CONFIGS / f"{value}.py"
            arg = f"--config={path if not Path(value).is_file() and path.is_file() else value}"
        out.append(arg)
        i += 1
    return out


def main(argv) -> None:
    del argv
    import jax
    from absl import logging

    logging.set_verbosity(logging.WARNING)  # orbax logs every file it writes at INFO

    from jaxmvd.train.experiment import run_experiment
    from jaxmvd.train.settings import settings_from_dict

    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize()
    config = _CONFIG.value
    workdir = Path(_WORKDIR.value or f"runs/{config.name}")
    workdir.mkdir(parents=True, exist_ok=True)
    if jax.process_index() == 0:
        (workdir / "config.json").write_text(config.to_json_best_effort(indent=2) + "\n")
        print(f"config {config.name} -> {workdir} on {jax.device_count()} device(s), "
              f"{jax.process_count()} process(es)")
    c = config.to_dict()
    c.pop("transfer", None)  # a transfer config's targets: scored by experiments/transfer.py, not here
    try:
        out = run_experiment(workdir, settings_from_dict(c))
    except FileNotFoundError as e:  # data not where the config points: say which, no traceback
        sys.exit(f"error: {e}\n(where to get each dataset and which config entry points at it: "
                 "docs/training.md)")
    if out and jax.process_index() == 0:
        print(f"wrote {workdir}/eval.json ({', '.join(out)})")


if __name__ == "__main__":
    from absl import app, flags
    from ml_collections import config_flags

    _CONFIG = config_flags.DEFINE_config_file("config", str(CONFIGS / "default.py"), "config name or file")
    _WORKDIR = flags.DEFINE_string("workdir", None, "work directory (default runs/CONFIG_NAME)")
    sys.argv = _resolve_config_argument(sys.argv)
    app.run(main)
