"""TSDF fusion: seconds per keyframe of integration and of meshing, peak memory, against Open3D.

    python benchmarks/fusion.py [--voxel 0.02] [--repeats 3]

The main job's held-out keyframes (the embedded sample's frames 150-199, every 5th) at 240x320,
their GT depth maps (the cost does not depend on the values), fused at --voxel into the volume
`jaxmvd.fusion.volume_spec` bounds them with: jaxmvd's jitted scan (compile apart), then
scikit-image's marching cubes; in the same run Open3D's CPU integration of the same maps
(UniformTSDFVolume, a cube of the volume's largest side: it has no box) and its mesh
extraction. Medians over --repeats; peak = XLA's planned temporaries and arguments of the fusion
program, and the process's peak RSS.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxmvd.data import EMBEDDED_SAMPLE, open_sequence, prepare_frame  # noqa: E402
from jaxmvd.fusion import extract_mesh, pixel_weights, volume_spec  # noqa: E402
from jaxmvd.fusion.tsdf import _fuse, _per_frame, empty_volume  # noqa: E402


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--voxel", type=float, default=0.02)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320))
    args = parser.parse_args()
    size = tuple(args.size)

    seq = open_sequence(EMBEDDED_SAMPLE)
    keyframes = list(range(150, 200, 5))
    prepared = [prepare_frame(seq[k], size) for k in keyframes]
    depths = np.stack([p[2] for p in prepared]).astype(np.float32)
    images = np.stack([p[0] for p in prepared]).astype(np.float32)
    Ks = np.stack([p[1] for p in prepared])
    poses = np.stack([seq.cam_to_world[k] for k in keyframes])
    n = len(keyframes)
    spec = volume_spec(depths, Ks, poses, voxel=args.voxel)
    weights = pixel_weights(depths, mode="uniform")
    call = (empty_volume(spec), jnp.asarray(spec.centres()), jnp.float32(spec.trunc), jnp.asarray(depths),
            jnp.asarray(weights), jnp.asarray(images), jnp.asarray(_per_frame(Ks, n), jnp.float32),
            jnp.asarray(poses, jnp.float32))
    t = time.perf_counter()
    compiled = _fuse.lower(*call).compile()
    compile_s = time.perf_counter() - t
    memory = compiled.memory_analysis()
    planned = (memory.temp_size_in_bytes + memory.argument_size_in_bytes + memory.output_size_in_bytes
               if memory is not None else float("nan"))
    volume = jax.tree.map(np.asarray, compiled(*call))
    integrate_s = _median_time(lambda: jax.block_until_ready(compiled(*call)), args.repeats)
    mesh_s = _median_time(lambda: extract_mesh(volume, spec), args.repeats)
    vertices, faces, _ = extract_mesh(volume, spec)
    nx, ny, nz = spec.shape
    print(f"{n} keyframes at {size[0]}x{size[1]}, voxel {args.voxel} m: {nx}x{ny}x{nz} = "
          f"{spec.num_voxels / 1e6:.1f} M voxels; {len(faces)} faces")
    print(f"jaxmvd: integration {1e3 * integrate_s / n:.1f} ms per keyframe ({integrate_s:.2f} s for {n}; "
          f"compile {compile_s:.1f} s), meshing {mesh_s:.2f} s, planned XLA memory {planned / 2**20:.0f} "
          f"MiB, peak RSS so far {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:.0f} MiB")

    try:
        import open3d as o3d
    except ImportError as err:
        print(f"Open3D not available ({err}): no comparison")
        return
    intrinsics = [o3d.camera.PinholeCameraIntrinsic(size[1], size[0], K[0, 0], K[1, 1], K[0, 2], K[1, 2])
                  for K in Ks]
    rgbds = [o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(image.astype(np.uint8))), o3d.geometry.Image(depth),
        depth_scale=1.0, depth_trunc=1e6, convert_rgb_to_intensity=False)
        for image, depth in zip(images, depths)]
    side = max(nx, ny, nz)
    # (Open3D 0.20's ScalableTSDFVolume integrated these float depth maps into an empty mesh here,
    # so only the dense volume is compared.)
    volumes = {
        f"UniformTSDFVolume ({side}^3)": lambda: o3d.pipelines.integration.UniformTSDFVolume(
            length=side * args.voxel, resolution=side, sdf_trunc=spec.trunc,
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
            origin=np.asarray(spec.origin, np.float64).reshape(3, 1)),
    }
    for name, make in volumes.items():
        holder = {}

        def integrate(make=make, holder=holder):
            holder["v"] = make()
            for rgbd, intrinsic, pose in zip(rgbds, intrinsics, poses):
                holder["v"].integrate(rgbd, intrinsic, np.linalg.inv(pose))

        seconds = _median_time(integrate, args.repeats)
        meshing = _median_time(lambda holder=holder: holder["v"].extract_triangle_mesh(), args.repeats)
        print(f"Open3D {name}: integration {1e3 * seconds / n:.1f} ms per keyframe ({seconds:.2f} s), "
              f"meshing {meshing:.2f} s")
    print(f"peak RSS of this process {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:.0f} MiB")


if __name__ == "__main__":
    main()
