"""One process of the multi-process test (tests/test_distributed.py), or the single-process run.

    python tests/distributed_worker.py PROCESS_ID NUM_PROCESSES PORT OUT.npz

Each process fakes 2 CPU devices; with NUM_PROCESSES > 1 they join through
`jax.distributed.initialize` over localhost with gloo CPU collectives, read their own share of
every global batch, and train the tiny DRN for 2 steps with the shared loop (`fit`).
"""

import os
import sys

process_id, num_processes, port, out = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
# Exact float32 math, as tests/conftest.py (EXACT_MATH) and for the same reason.
os.environ["XLA_FLAGS"] = (f"--xla_force_host_platform_device_count={4 // num_processes} "
                           "--xla_cpu_enable_platform_dependent_math=false")
os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402

jax.config.update("jax_cpu_collectives_implementation", "gloo")
if num_processes > 1:
    jax.distributed.initialize(f"localhost:{port}", num_processes=num_processes, process_id=process_id)

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import optax  # noqa: E402

from jaxmvd.models import DRN, init_variables  # noqa: E402
from jaxmvd.train import drn_loss_fn  # noqa: E402
from jaxmvd.train.data import DRNBatches  # noqa: E402
from jaxmvd.train.loop import fit  # noqa: E402
from jaxmvd.train.settings import LoopSettings  # noqa: E402


def examples(n=8, size=(64, 64)):
    rng = np.random.default_rng(0)
    h, w = size
    normals = rng.normal(size=(n, h, w, 3)).astype(np.float32)
    return {"image": rng.uniform(0, 1, (n, h, w, 3)).astype(np.float32),
            "normals": normals / np.linalg.norm(normals, axis=-1, keepdims=True),
            "tri_depth": rng.uniform(0.5, 4.0, (n, h, w, 1)).astype(np.float32),
            "confidence": np.abs(rng.normal(size=(n, h, w, 2))).astype(np.float32),
            "gt_depth": rng.uniform(0.5, 4.0, (n, h, w)).astype(np.float32)}


data = examples()
model = DRN(irm="surrogate", iterations=1, config="tiny")
variables = init_variables(model, jax.random.key(0),
                           *(data[k][:1] for k in ("image", "normals", "tri_depth", "confidence")))
batches = DRNBatches(data, 4, seed=0, flip=True, process_index=jax.process_index(),
                     process_count=jax.process_count())
workdir = Path(out).with_suffix("") / f"process{process_id}"
final, records = fit("drn", lambda axis: drn_loss_fn(model.clone(axis_name=axis)),
                     optax.sgd(1e-3, momentum=0.9), variables, batches, workdir,
                     LoopSettings(steps=2, checkpoint_every=100, progress=False), loss_reduction="sum")
if jax.process_index() == 0:
    flat = {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(final)}
    np.savez(out, **flat)
losses = [r["loss"] for r in records]
print(f"process {process_id}: {jax.process_count()} processes, {jax.device_count()} devices, losses {losses}")
