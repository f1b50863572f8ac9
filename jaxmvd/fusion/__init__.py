"""From depth maps to a 3-D model: sigma-weighted TSDF fusion in JAX (`tsdf`), meshes by marching
cubes and mesh metrics (`mesh`)."""

from jaxmvd.fusion.mesh import extract_mesh, mesh_metrics, observed_points, sample_surface, write_mesh
from jaxmvd.fusion.tsdf import VolumeSpec, fuse, integrate, pixel_weights, volume_spec

__all__ = ["VolumeSpec", "extract_mesh", "fuse", "integrate", "mesh_metrics", "observed_points",
           "pixel_weights", "sample_surface", "volume_spec", "write_mesh"]
