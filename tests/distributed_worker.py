"""One process of the multi-process test (tests/test_distributed.py), or the single-process run.

    python tests/distributed_worker.py PROCESS_ID NUM_PROCESSES PORT OUT.npz DATASET

Each process fakes 2 CPU devices; with NUM_PROCESSES > 1 they join through
`jax.distributed.initialize` over localhost with gloo CPU collectives, prepare their shares of
the dataset's cache, read their own share of every global batch through the grain loader, and
train the tiny DRN for 2 steps with the shared loop (`fit`).
"""

import os
import sys

process_id, num_processes, port, out = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
dataset = sys.argv[5]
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

from jaxmvd.data.dataset import parse_sources  # noqa: E402
from jaxmvd.models import DRN, init_variables  # noqa: E402
from jaxmvd.train import drn_loss_fn  # noqa: E402
from jaxmvd.train.input_pipeline import GrainBatches  # noqa: E402
from jaxmvd.train.loop import fit  # noqa: E402
from jaxmvd.train.prepare import prepared_cache  # noqa: E402
from jaxmvd.train.settings import DataSettings, LoopSettings  # noqa: E402

# The synthetic dataset the test wrote: each process prepares its share of the scenes, all
# meet, then each reads its own share of every global batch through the grain loader.
d = DataSettings(train=parse_sources(f"dataset:{dataset}"), eval=(), size=(64, 64))
cache = prepared_cache(d.train, d, Path(dataset) / "cache", progress=False)
model = DRN(irm="surrogate", iterations=1, config="tiny")
first = cache[0]
variables = init_variables(model, jax.random.key(0),
                           *(first[k][None] for k in ("image", "normals", "tri_depth", "confidence")))
batches = GrainBatches(cache, 4, 2, seed=0, flip=True)  # ShardByJaxProcess
workdir = Path(out).with_suffix("") / f"process{process_id}"
final, records = fit("drn", lambda axis: drn_loss_fn(model.clone(axis_name=axis)),
                     optax.sgd(1e-3, momentum=0.9), variables, batches, workdir,
                     LoopSettings(steps=2, checkpoint_every=100, progress=False), loss_reduction="sum")
share = GrainBatches(cache, 4, 2, seed=0, flip=True)  # what this process read, again
read = {f"step{i}": share(i)["gt_depth"] for i in range(2)}
np.savez(Path(out).with_suffix(f".share{process_id}.npz"), **read)
if jax.process_index() == 0:
    flat = {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(final)}
    np.savez(out, **flat)
losses = [r["loss"] for r in records]
print(f"process {process_id}: {jax.process_count()} processes, {jax.device_count()} devices, losses {losses}")
