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
# One persistent compilation cache for the whole run, shared with the subprocesses that tests
# start (the smoke runs compile the same train and inference steps several times).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), "jaxmvd_test_jit_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_sequence(name: str) -> Path:
    """Path of a sample under ../shared/data, skipping the test where it is absent."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    return path


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """(workdir, eval summary) of one `--config smoke` training run on 1 device, shared by the
    tests that need a trained checkpoint (read-only)."""
    from experiments.configs import smoke
    from jaxmvd.train.experiment import run_experiment
    from jaxmvd.train.settings import settings_from_dict

    workdir = tmp_path_factory.mktemp("smoke1")
    c = smoke.get_config().to_dict()
    c["loop"].update(progress=False, num_devices=1)
    return workdir, run_experiment(workdir, settings_from_dict(c))
