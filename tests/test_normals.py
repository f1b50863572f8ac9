"""Surface-normal sources: normal images, normals of depth, the small learned network."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_init

from jaxmvd.data import SyntheticSequence
from jaxmvd.data.normals import (
    decode_normal_image,
    encode_normal_image,
    read_normal_image,
    surface_normals,
    write_normal_image,
)
from jaxmvd.data.sample import prepare_frame
from jaxmvd.models.normal_net import NormalNet, angular_error_deg, normal_loss
from jaxmvd.train.normals import evaluate_normals, normal_targets, train_normal_net


def _unit(rng, shape):
    n = rng.normal(size=shape)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def test_normal_image_round_trip(tmp_path):
    n = _unit(np.random.default_rng(0), (16, 24, 3))
    np.testing.assert_array_equal(encode_normal_image(np.ones((1, 1, 3))), 0)  # FrameNet: 1 - p/127.5
    np.testing.assert_allclose(decode_normal_image(encode_normal_image(n)), n, atol=0.02)
    path = tmp_path / "n.png"
    write_normal_image(path, n)
    back = read_normal_image(path)
    np.testing.assert_allclose(back, n, atol=0.02)
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), 1.0, atol=1e-5)
    assert read_normal_image(path, (8, 12)).shape == (8, 12, 3)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        read_normal_image(tmp_path / "missing.png")


def test_normals_of_a_plane_from_depth():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]], np.float32)
    v, u = np.mgrid[0:48, 0:64].astype(np.float32)
    # Plane n.X = -2 with n = unit(0.3, -0.2, -1) facing the camera: depth = -2 / (n . ray).
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    ray = np.stack([(u - 32) / 100, (v - 24) / 100, np.ones_like(u)], -1)
    depth = (-2.0 / (ray @ n)).astype(np.float32)
    normals = np.asarray(surface_normals("depth", depth=depth, K=K))
    np.testing.assert_allclose(normals[1:-1, 1:-1], np.broadcast_to(n, (46, 62, 3)), atol=1e-4)
    with pytest.raises(ValueError, match="unknown normal source"):
        surface_normals("dorn", image=np.zeros((1, 16, 16, 3)))
    with pytest.raises(ValueError, match="needs depth and K"):
        surface_normals("depth", depth=depth)


def test_normal_loss_and_angular_error():
    rng = np.random.default_rng(0)
    target = _unit(rng, (2, 8, 8, 3))
    target[0, :4] = 0.0  # undefined
    assert float(normal_loss(jnp.asarray(target), jnp.asarray(target))) == pytest.approx(0.0, abs=1e-6)
    opposite = float(normal_loss(-jnp.asarray(target), jnp.asarray(target)))
    assert opposite == pytest.approx(2.0, rel=1e-5)
    err = np.asarray(angular_error_deg(jnp.asarray(target), jnp.asarray(target)))
    assert np.all(np.isnan(err[0, :4])) and np.nanmax(err) < 0.1
    assert evaluate_normals(target, target)["<11.25"] == 100.0


def test_normal_net_learns_synthetic_normals():
    seq = SyntheticSequence(num_frames=6, size=(64, 64), seed=3)
    frames = [prepare_frame(seq[i], (64, 64)) for i in range(6)]
    images = np.stack([f[0] / 255.0 for f in frames]).astype(np.float32)
    targets = np.stack([normal_targets(f[2], f[1]) for f in frames])
    model = NormalNet(widths=(8, 16, 16, 16))
    out = jax.jit(model.apply)(jit_init(model, jax.random.key(0), jnp.asarray(images[:1])),
                               jnp.asarray(images[:1]))
    assert out.shape == (1, 64, 64, 3)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(out), axis=-1), 1.0, atol=1e-5)
    model, variables, losses = train_normal_net(images, targets, steps=40, batch_size=2, learning_rate=3e-3,
                                                model=model, progress=False)
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), (losses[:5], losses[-5:])
    pred = surface_normals("network", image=images[:2], network=(model, variables))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(pred), axis=-1), 1.0, atol=1e-5)
