"""Test setup: 4 fake CPU devices for pmap checks; implicit rank promotion is an error."""

import os
import tempfile

# Exact float32 math: with XLA:CPU's platform-dependent approximations of transcendental
# functions the DRN's outputs move by only ~4e-6 relative, but a single-device gradient is off by
# several per cent on some leaves (tests/test_train_core.py, resnet_depth bn1 bias: 6 % on an
# AVX2-only CPU, where float64 agrees with the exact-math gradient to 5e-5;
# benchmarks/xla_cpu_flags.py). The tests check jaxmvd's code, not XLA's approximations.
EXACT_MATH = "--xla_cpu_enable_platform_dependent_math=false"
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count=4 {EXACT_MATH}")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Most of the suite's time is XLA compiling networks that then run once on tiny inputs, so the
# tests compile with XLA's optimisation passes off (as Flax's example tests do): compiles about
# 1.5x faster, the numbers unchanged beyond float32 round-off. Training and benchmarks keep them.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# Parameter initialisation with threefry compiles hundreds of random-bit kernels (the tiny DRN's
# jitted init: 26 s against 8 s with RBG on this CPU). The tests check the networks, not the
# random bits of their initial weights; training keeps JAX's default threefry.
os.environ.setdefault("JAX_DEFAULT_PRNG_IMPL", "unsafe_rbg")
# One persistent compilation cache for the whole run, shared with the subprocesses that tests
# start (the smoke runs compile the same train and inference steps several times); one folder
# per host instruction set, so that a /tmp kept from a run on another CPU is never read here.
from jaxmvd.xla_cache import host_cache_dir  # noqa: E402  (imports no JAX)

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      host_cache_dir(os.path.join(tempfile.gettempdir(), "jaxmvd_test_jit_cache")))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def jit_init(model, key, *args, **kwargs):
    """`model.init(key, *args, **kwargs)`, jitted (eagerly, init compiles each of its hundreds of
    ops on its own) and remembered for the rest of the test run.

    Compiling an init costs ~8 s whatever the input (its random initialisers, not the network),
    and many tests initialise the same network: the variables are kept in a folder shared by the
    xdist workers for this run only (`pytest_configure`), keyed by the module's fields, the
    inputs' shapes and the key. A DRN or RAFT is initialised on one canonical input (zeros of
    batch 1 at 64x64; the DRN with K = 1): their variables depend on neither the input's size nor
    K (tests/test_drn.py and test_raft.py check), so more tests share one init."""
    import hashlib
    import pickle

    import numpy as np

    from jaxmvd.models import DRN, RAFT, init_variables

    if isinstance(model, (DRN, RAFT)):
        args = tuple(jnp.zeros((1, 64, 64) + a.shape[3:], a.dtype) for a in args)
        if isinstance(model, DRN):
            model = model.for_init()
    key_data = jax.random.key_data(key) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    leaves = jax.tree.leaves(args)
    shapes = [(np.shape(a), str(getattr(a, "dtype", None) or np.result_type(a))) for a in leaves]
    spec = repr((repr(model), str(jax.tree.structure(args)), shapes, sorted(kwargs.items()),
                 str(key.dtype), np.asarray(key_data).tolist()))
    store = os.environ.get(_INIT_STORE)
    path = Path(store) / (hashlib.sha256(spec.encode()).hexdigest() + ".pkl") if store else None
    if path is not None and path.is_file():
        with open(path, "rb") as f:
            return jax.tree.map(jnp.asarray, pickle.load(f))
    variables = init_variables(model, key, *args, **kwargs)
    if path is not None:
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            pickle.dump(jax.tree.map(np.asarray, variables), f)
        os.replace(tmp, path)  # atomic: a worker reading it never sees half a file
    return variables


_INIT_STORE = "JAXMVD_TEST_INIT_STORE"


def pytest_configure(config):
    """One folder of remembered inits (jit_init) per test run, made by the controlling process
    before the xdist workers start (they inherit its environment), removed at the end."""
    if not hasattr(config, "workerinput") and _INIT_STORE not in os.environ:
        os.environ[_INIT_STORE] = tempfile.mkdtemp(prefix="jaxmvd_test_inits_")
        config._jaxmvd_init_store = os.environ[_INIT_STORE]


def pytest_unconfigure(config):
    import shutil

    store = getattr(config, "_jaxmvd_init_store", None)
    if store:
        shutil.rmtree(store, ignore_errors=True)
        os.environ.pop(_INIT_STORE, None)


def shared_sequence(name: str) -> Path:
    """Path of a sample under ../shared/data, skipping the test where it is absent."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    return path


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory, worker_id):
    """(workdir, eval summary as run_experiment returned it) of one `--config smoke` training run
    on 1 device, shared read-only by the tests that need a trained checkpoint: trained once per
    test run, by the first pytest-xdist worker that asks; the others wait for it and reuse it."""
    import json
    import shutil

    from filelock import FileLock

    from experiments.configs import smoke
    from jaxmvd.train.experiment import run_experiment
    from jaxmvd.train.settings import settings_from_dict

    root = tmp_path_factory.getbasetemp()
    root = root if worker_id == "master" else root.parent  # the workers' common folder
    workdir, returned = root / "smoke_run", root / "smoke_run.json"
    with FileLock(str(root / "smoke_run.lock")):
        if not returned.is_file():
            shutil.rmtree(workdir, ignore_errors=True)  # a half-finished run of an earlier worker
            c = smoke.get_config().to_dict()
            c["loop"].update(progress=False, num_devices=1)
            out = run_experiment(workdir, settings_from_dict(c))
            returned.write_text(json.dumps(out))
    return workdir, json.loads(returned.read_text())


# The end-to-end tier's longest tests (measured here), started first so that both workers
# finish at about the same time; the rest follow in collection order.
SLOW_FIRST = ("test_compare_irm_smoke_writes_one_finite_row_per_variant",
              "test_flow_and_joint_stages_train_raft_with_the_drn", "test_two_processes_equal_one",
              "test_four_devices_give_the_one_device_losses",
              "test_joint_loss_reaches_raft_through_the_triangulation",
              "test_raft_pmap_step_equals_single_device_step")


def pytest_collection_modifyitems(config, items):
    if config.getoption("markexpr") == "slow":
        rank = {name: i for i, name in enumerate(SLOW_FIRST)}
        # A stable sort: the rest keep their order.
        items.sort(key=lambda item: rank.get(item.originalname, len(rank)))


def pytest_xdist_make_scheduler(config, log):
    """The end-to-end tier (`-m slow`) is a few long tests, most of them in one file: spread them
    test by test instead of file by file (the training run they share is made once, under a
    lock). Every other run keeps pyproject's --dist loadfile."""
    if config.getoption("markexpr") == "slow":
        from xdist.scheduler import LoadScheduling

        return LoadScheduling(config, log)
    return None
