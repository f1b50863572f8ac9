"""Poses from images alone: structure from motion with pycolmap (`jaxmvd poses`), and camera
paths compared up to a similarity (Sim(3) alignment, ATE)."""

from jaxmvd.sfm.align import Sim3, path_length, trajectory_error, umeyama
from jaxmvd.sfm.reconstruct import MARKER, PosesSettings, reconstruct_sequence

__all__ = ["MARKER", "PosesSettings", "Sim3", "path_length", "reconstruct_sequence", "trajectory_error",
           "umeyama"]
