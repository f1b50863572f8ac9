"""Bad and unusual input a user will hit, one case per test, named in the case's own words: each
stops early naming the file, frame or setting and why, or does the right thing (docs/sequences.md
"When something is wrong"). Tiny data made in each test; the commands that need a trained
checkpoint use the shared smoke run."""

import json
import shutil

import cv2
import numpy as np
import pytest

from jaxmvd.cli import main
from jaxmvd.data import SyntheticSequence, open_sequence


@pytest.fixture(scope="module")
def synthetic():
    return SyntheticSequence(num_frames=10, size=(48, 64), seed=5)


def test_a_truncated_jpeg_is_refused_naming_the_file(synthetic, tmp_path):
    folder = synthetic.write_scannet(tmp_path / "scan")
    path = folder / "color" / "4.jpg"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # half the file: libjpeg would decode the rest grey
    seq = open_sequence(folder)
    seq[3]  # the others still read
    with pytest.raises(ValueError, match=r"color/4\.jpg is a truncated JPEG"):
        seq[4]


def test_two_files_for_one_frame_number_are_refused_naming_both(synthetic, tmp_path):
    folder = synthetic.write_7scenes(tmp_path / "seven")
    shutil.copy(folder / "frame-000003.color.png", folder / "frame-3.color.png")
    with pytest.raises(ValueError, match=r"two files for frame 3: .*frame-000003\.color\.png and "
                                         r".*frame-3\.color\.png"):
        open_sequence(folder)


def test_a_dvmvs_folder_without_k_txt_opens_with_intrinsics(synthetic, tmp_path, capsys):
    folder = synthetic.write_dvmvs(tmp_path / "dvmvs")
    K = np.loadtxt(folder / "K.txt")
    (folder / "K.txt").unlink()
    with pytest.raises(FileNotFoundError, match="K.txt not found.*--intrinsics"):
        open_sequence(folder)
    np.savetxt(tmp_path / "K_elsewhere.txt", K)
    for fmt in ("auto", "dvmvs"):
        seq = open_sequence(folder, fmt, intrinsics=tmp_path / "K_elsewhere.txt")
        assert seq.format == "dvmvs" and len(seq) == 10
        np.testing.assert_allclose(seq.intrinsics[0], K)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    assert main(["check", str(folder), "--offsets", "-1", "1", "--fx", str(fx), "--fy", str(fy),
                 "--cx", str(cx), "--cy", str(cy)]) in (0, 1)
    assert "10 frames" in capsys.readouterr().out


def test_a_malformed_camera_intrinsics_txt_is_named(synthetic, tmp_path):
    folder = synthetic.write_7scenes(tmp_path / "seven")
    (folder / "camera-intrinsics.txt").write_text("585 0 320\n0 585 two-forty\n0 0 1\n")
    with pytest.raises(ValueError, match=r"camera-intrinsics\.txt: cannot parse intrinsics"):
        open_sequence(folder)
    bad = tmp_path / "K.txt"
    bad.write_text("fx=585\n")
    with pytest.raises(ValueError, match=r"K\.txt: cannot parse intrinsics"):
        open_sequence(synthetic.write_dvmvs(tmp_path / "dvmvs"), intrinsics=bad)


def test_depth_tiff_files_are_named_as_a_format_that_is_not_read(synthetic, tmp_path):
    folder = synthetic.write_7scenes(tmp_path / "seven")
    for path in sorted(folder.glob("*.depth.png")):
        cv2.imwrite(str(path.with_suffix(".tiff")), cv2.imread(str(path), cv2.IMREAD_UNCHANGED))
        path.unlink()
    with pytest.raises(FileNotFoundError, match=r"10 depth file\(s\) such as .*frame-000000\.depth\.tiff "
                                                r"have a suffix that is not read.*16-bit PNG"):
        open_sequence(folder)


def _json_lines(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
