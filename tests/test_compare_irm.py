"""compare_irm.py at smoke size: the table has one finite row per variant."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = ("surrogate", "grad", "grad_fo", "solver", "solver_implicit", "none")


@pytest.mark.slow
def test_compare_irm_smoke_writes_one_finite_row_per_variant(tmp_path):
    cmd = [sys.executable, str(ROOT / "experiments" / "compare_irm.py"), "--config", "smoke",
           "--workdir", str(tmp_path), "--config.model.iterations=1", "--config.optim.steps=2",
           "--config.data.train=embedded:0:12:3", "--config.data.eval=embedded:40:47:2",
           "--config.loop.progress=False", "--config.loop.num_devices=1", "--nocosts"]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    table = json.loads((tmp_path / "compare_irm.json").read_text())
    assert set(VARIANTS) <= set(table)
    for variant in VARIANTS:
        (entry,) = table[variant].values()  # one K each: 1 (0 for none)
        for metric in ("rmse", "abs_rel", "delta_1.25", "ause"):
            assert math.isfinite(entry[metric]), (variant, metric)
        assert len(entry["rmse_per_step"]) == (1 if variant == "none" else 2)
    # The main table's rows (the per-step table's have 4 columns).
    rows = [line for line in (tmp_path / "compare_irm.md").read_text().splitlines()
            if re.match(r"\| (surrogate|grad|grad_fo|solver|solver_implicit|none) \| \d \| \d", line)
            and line.count("|") == 11]
    assert sorted(r.split("|")[1].strip() for r in rows) == sorted(VARIANTS)
    assert all("nan" not in r for r in rows)
    assert (tmp_path / "compare_irm_metrics.png").is_file() and (tmp_path / "compare_irm_steps.png").is_file()
    gradients = table["_gradients"]
    assert [g["pair"] for g in gradients] == [["grad", "grad_fo"], ["solver", "solver_implicit"]]
