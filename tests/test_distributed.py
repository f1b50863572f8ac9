"""Multi-host data parallelism on one machine: two processes (jax.distributed over localhost,
gloo CPU collectives, 2 fake devices each) train to the same parameters as one process with
4 devices."""

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

WORKER = Path(__file__).with_name("distributed_worker.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    """Two processes prepare their shares of a synthetic dataset's cache, read disjoint shares
    of every global batch through the grain loader that together are the one-process batch, and
    train to the one-process parameters."""
    from jaxmvd.data.synthetic import write_dataset

    dataset = tmp_path / "dataset"
    write_dataset(dataset, 4, 8, (64, 64), progress=False)
    port = _free_port()
    two = [subprocess.Popen([sys.executable, str(WORKER), str(i), "2", str(port), str(tmp_path / "two.npz"),
                             str(dataset)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    # The single-process reference runs after the pair, not beside it: on a loaded 2-core
    # machine a third process starved the pair's gloo rendezvous past its 30 s deadline.
    outputs = [p.communicate(timeout=600)[0] for p in two]
    one = subprocess.run([sys.executable, str(WORKER), "0", "1", "0", str(tmp_path / "one.npz"),
                          str(dataset)],
                         capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stdout + one.stderr
    for p, text in zip(two, outputs):
        assert p.returncode == 0, text
    assert "2 processes, 4 devices" in outputs[0]
    # Both processes prepared a share of the scenes; each read its half of every global batch.
    assert len(list((dataset / "cache").glob("*/index.*.jsonl"))) == 2
    whole = np.load(tmp_path / "one.share0.npz")
    halves = [np.load(tmp_path / f"two.share{i}.npz") for i in range(2)]
    for step in ("step0", "step1"):
        assert halves[0][step].shape[0] == 2
        np.testing.assert_array_equal(np.concatenate([h[step] for h in halves]), whole[step])
    a, b = np.load(tmp_path / "two.npz"), np.load(tmp_path / "one.npz")
    assert set(a) == set(b) and len(a) > 10
    for key in a:
        tol = 1e-3 * np.abs(b[key]).max() + 1e-6  # float32 reduction order differs
        np.testing.assert_allclose(a[key], b[key], rtol=0, atol=tol, err_msg=key)
