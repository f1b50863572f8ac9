"""Posed RGB-D sequences: readers, the sample builder, procedural scenes, the embedded sample."""

from pathlib import Path

from jaxmvd.data.readers import FORMATS, detect_format, open_sequence
from jaxmvd.data.sample import SAMPLE_KEYS, build_sample, photometric_error, prepare_frame
from jaxmvd.data.sequence import Frame, RescaledSequence, Sequence, check_intrinsics, check_pose
from jaxmvd.data.synthetic import SyntheticScene, SyntheticSequence, random_trajectory

# The DeepVideoMVS HoloLens sample (MIT, 200 frames at 240x320), shipped with the package.
EMBEDDED_SAMPLE = Path(__file__).parent / "embedded" / "hololens_dvmvs"

__all__ = [
    "EMBEDDED_SAMPLE",
    "FORMATS",
    "SAMPLE_KEYS",
    "Frame",
    "RescaledSequence",
    "Sequence",
    "SyntheticScene",
    "SyntheticSequence",
    "build_sample",
    "check_intrinsics",
    "check_pose",
    "detect_format",
    "open_sequence",
    "photometric_error",
    "prepare_frame",
    "random_trajectory",
]
