"""Readers for the on-disk layouts of DESIGN "Data", with format auto-detection.

Every reader returns a `Sequence` of camera-to-world poses (metres, OpenCV axes). Missing
files, count mismatches and malformed poses or intrinsics raise errors naming the file.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np

from jaxmvd.data.sequence import Sequence, _listing, check_pose

FORMATS = ("scannet", "7scenes", "dvmvs", "tum", "colmap", "demon")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

# TUM RGB-D calibrations of the three Freiburg Kinects (vision.in.tum.de, "File Formats").
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
# 7-Scenes' published calibration, used when a folder has no camera-intrinsics.txt.
SEVEN_SCENES_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def _load_matrix(path: Path, shape: tuple[int, ...], what: str) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    try:
        values = np.loadtxt(path, dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{path}: cannot parse {what}: {err}") from None
    if values.size != int(np.prod(shape)):
        raise ValueError(f"{path}: {what} must have {np.prod(shape)} numbers, found {values.size}")
    return values.reshape(shape)


def _read_numbers(path: Path, what: str) -> np.ndarray:
    """The numbers of a text file (np.loadtxt), or an error naming the file and what it holds."""
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    try:
        return np.loadtxt(path, dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{path}: cannot parse {what} (whitespace-separated numbers): {err}") from None


def _load_intrinsics(path: Path) -> np.ndarray:
    """3x3 K from a text file holding a 3x3 matrix or a 4x4 one with K top-left (ScanNet)."""
    values = _read_numbers(path, "intrinsics")
    if values.shape == (4, 4):
        return values[:3, :3]
    if values.shape != (3, 3):
        raise ValueError(f"{path}: intrinsics must be a 3x3 (or ScanNet 4x4) matrix, got {values.shape}")
    return values


def _matching(path: Path, folder: Path, suffixes) -> Path | None:
    """The file in `folder` with `path`'s stem and one of `suffixes`, or None."""
    for suffix in suffixes:
        candidate = folder / (path.stem + suffix)
        if candidate.is_file():
            return candidate
    return None


def _numbered(folder: Path, pattern: str) -> dict[int, Path]:
    """{frame number: path} of the files in `folder` whose name fully matches `pattern` (a regex
    with one group, the number)."""
    regex = re.compile(pattern, re.IGNORECASE)
    out = {}
    for path in sorted(folder.iterdir()) if folder.is_dir() else ():
        match = regex.fullmatch(path.name)
        if match:
            number = int(match.group(1))
            if number in out:  # frame-0938.* beside frame-000938.*: which one is the frame?
                raise ValueError(f"two files for frame {number}: {out[number]} and {path}; keep one")
            out[number] = path
    return out


def _other_suffixes(folder: Path, pattern: str) -> list[Path]:
    """Files in `folder` that match `pattern` but for their suffix (e.g. .depth.tiff where
    .depth.png is read): named when a part's files are missing."""
    stem = re.sub(r"\\\.\(\?:[^)]*\)$", "", pattern)
    regex = re.compile(stem + r"\.\w+", re.IGNORECASE)
    plain = re.compile(pattern, re.IGNORECASE)
    return sorted(p for p in (folder.iterdir() if folder.is_dir() else ())
                  if regex.fullmatch(p.name) and not plain.fullmatch(p.name))


def _leave_out(root: Path, total: int, lacking: dict[str, list[str]], missing_files: list[str], needs: str,
               strict: bool, hint: str = "") -> None:
    """Frames that lack a file ({frame: [parts it lacks]}, of `total`) are left out with one warning
    listing them; `strict`, or fewer than 2 frames left, makes it an error naming the files."""
    if not lacking:
        return
    left = total - len(lacking)
    if strict or left < 2:
        why = (f"only {left} of {total} frames have all of: {needs}" if left < 2
               else f"every frame needs all of: {needs} (strict)")
        raise FileNotFoundError(f"{root}: frame file(s) missing: {_listing(missing_files, 5)}; {why}{hint}")
    listed = [f"{name} (no {'/'.join(parts)})" for name, parts in lacking.items()]
    warnings.warn(f"{root}: left out {len(lacking)} of {total} frames that lack a file: {_listing(listed)}; "
                  f"the others keep their names (strict=True or --strict refuses the folder instead){hint}",
                  stacklevel=4)


def _frame_table(root: Path, parts: dict[str, tuple[Path, str, str]], strict: bool = False
                 ) -> tuple[list[int], dict]:
    """Frames keyed by their file number: {part: [path per frame]} for the numbers that have every
    part.

    parts: {part: (folder, regex with the number as its group, expected name for messages)}.
    A number that some part lacks (real releases ship e.g. more depth maps than colour images) is
    left out by number, with one warning listing the frames and what each lacks, so that no later
    frame shifts; with `strict` it is an error naming the missing files. Fewer than 2 complete
    frames is an error. Gaps in the numbering (a number with no file at all) are reported."""
    found = {part: _numbered(folder, pattern) for part, (folder, pattern, _) in parts.items()}
    numbers = sorted(set().union(*found.values()))
    if not numbers:
        raise ValueError(f"{root}: no frames found (files named like "
                         f"{', '.join(str(f / e.format(n=0)) for f, _, e in parts.values())})")
    lacking = {n: [part for part in parts if n not in found[part]] for n in numbers}
    lacking = {n: missing for n, missing in lacking.items() if missing}
    hints = []
    for part in {part for missing in lacking.values() for part in missing}:
        folder, pattern, expected = parts[part]
        others = _other_suffixes(folder, pattern)
        if others:
            hints.append(f"{len(others)} {part} file(s) such as {others[0]} have a suffix that is not "
                         f"read (expected like {expected.format(n=0)}): convert them"
                         + (" to 16-bit PNG (millimetres)" if part == "depth" else ""))
    _leave_out(root, len(numbers), {str(n): missing for n, missing in lacking.items()},
               [f"{parts[part][0] / parts[part][2].format(n=n)}" for n, missing in lacking.items()
                for part in missing], ", ".join(parts), strict, "".join(f". {h}" for h in sorted(hints)))
    complete = [n for n in numbers if n not in lacking]
    steps = np.diff(numbers)
    if len(steps):
        usual = int(np.bincount(steps).argmax())
        skipped = [f"{a + usual}..{b - usual}" if b - a > 2 * usual else f"{a + usual}"
                   for a, b in zip(numbers[:-1], numbers[1:]) if b - a > usual]
        if skipped:
            warnings.warn(f"{root}: frame numbers step by {usual} but skip {', '.join(skipped[:10])}"
                          f"{' ...' if len(skipped) > 10 else ''} (no files): those frames are absent",
                          stacklevel=3)
    return complete, {part: [found[part][n] for n in complete] for part in parts}


def _image_size(path: Path) -> tuple[int, int]:
    """(H, W) of an image file."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"cannot decode image file {path}")
    return image.shape[:2]


def read_scannet(root: Path, intrinsics=None, depth_scale: float = 1000.0, strict: bool = False) -> Sequence:
    """ScanNet SensReader export: color/N.jpg, depth/N.png|pgm (mm), pose/N.txt, intrinsic/.

    `intrinsics` replaces intrinsic/intrinsic_color.txt (intrinsic/ may then be absent; the depth
    maps are then taken as registered to the colour camera unless intrinsic_depth.txt exists, or
    `--depth-intrinsics` says otherwise). A folder without depth/ opens without depth maps. Poses
    with non-finite entries (lost tracking) are left out with a warning."""
    parts = {"colour": (root / "color", r"(\d+)\.(?:jpg|jpeg|png)", "{n}.jpg"),
             "depth": (root / "depth", r"(\d+)\.(?:png|pgm)", "{n}.png"),
             "pose": (root / "pose", r"(\d+)\.txt", "{n}.txt")}
    if not (root / "depth").is_dir():
        del parts["depth"]
    numbers, files = _frame_table(root, parts, strict)
    poses = [_load_matrix(p, (4, 4), "pose") for p in files["pose"]]
    colour_k, depth_k = root / "intrinsic" / "intrinsic_color.txt", root / "intrinsic" / "intrinsic_depth.txt"
    if intrinsics is not None:
        k_color = np.asarray(intrinsics, np.float64)
    elif colour_k.is_file():
        k_color = _load_intrinsics(colour_k)
    else:
        raise FileNotFoundError(f"{colour_k} not found: write the colour camera's K there, or pass "
                                "--intrinsics FILE or --fx --fy --cx --cy")
    n = len(numbers)
    k_depth = np.repeat(_load_intrinsics(depth_k)[None], n, 0) if depth_k.is_file() else None
    return Sequence(
        root, "scannet", [str(i) for i in numbers], files["colour"], np.asarray(poses),
        np.repeat(k_color[None], n, 0), files.get("depth"), depth_scale, k_depth, strict=strict,
    )


SEVEN_SCENES_SIZE = (480, 640)


def read_7scenes(root: Path, intrinsics=None, depth_scale: float = 1000.0, strict: bool = False) -> Sequence:
    """7-Scenes / tsdf-fusion: frame-N.color.(jpg|png), .depth.(png|pgm) (mm; 0 and 65535
    invalid), .pose.txt; flat or in color/ depth/ pose/ subfolders; camera-intrinsics.txt (a 3x3
    K). Frames are keyed by their number N. Without camera-intrinsics.txt (and no `intrinsics`),
    7-Scenes' published K is used only for 640x480 images."""
    split = (root / "pose").is_dir()
    folder = {part: (root / part if split else root) for part in ("color", "depth", "pose")}
    numbers, files = _frame_table(root, {
        "colour": (folder["color"], r"frame-(\d+)\.color\.(?:jpg|jpeg|png)", "frame-{n:06d}.color.png"),
        "depth": (folder["depth"], r"frame-(\d+)\.depth\.(?:png|pgm)", "frame-{n:06d}.depth.png"),
        "pose": (folder["pose"], r"frame-(\d+)\.pose\.txt", "frame-{n:06d}.pose.txt"),
    }, strict)
    poses = [_load_matrix(p, (4, 4), "pose") for p in files["pose"]]
    k_path = root / "camera-intrinsics.txt"
    if intrinsics is not None:
        K = np.asarray(intrinsics, np.float64)
    elif k_path.is_file():
        K = _load_intrinsics(k_path)
    else:
        size = _image_size(files["colour"][0])
        if size != SEVEN_SCENES_SIZE:
            raise ValueError(
                f"{root}: no camera-intrinsics.txt, and the images are {size[1]}x{size[0]}, not "
                f"7-Scenes' 640x480, so its published K (fx=fy=585, cx=320, cy=240) cannot be "
                f"theirs. Write the camera's 3x3 K to {k_path} (three rows 'fx 0 cx', '0 fy cy', "
                f"'0 0 1'), or pass --intrinsics FILE or --fx --fy --cx --cy")
        warnings.warn(f"{root}: no camera-intrinsics.txt, using 7-Scenes' fx=fy=585, cx=320, cy=240",
                      stacklevel=2)
        K = SEVEN_SCENES_K
    names = [f"frame-{i:06d}" for i in numbers]
    return Sequence(
        root, "7scenes", names, files["colour"], np.asarray(poses), np.repeat(K[None], len(names), 0),
        files["depth"], depth_scale, depth_invalid=(0, 65535), strict=strict,
    )


def read_dvmvs(root: Path, intrinsics=None, depth_scale: float = 1000.0, strict: bool = False) -> Sequence:
    """DeepVideoMVS: images/*.png, depth/*.png (mm), K.txt, poses.txt (one flattened 4x4 per
    line, camera-to-world, in sorted file-name order); `intrinsics` replaces K.txt (which may
    then be absent). Frames whose depth map is missing are left out with a warning (an error
    with `strict`)."""
    images = sorted(
        (p for p in (root / "images").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key
    )
    poses_path = root / "poses.txt"
    flat = np.atleast_2d(_read_numbers(poses_path, "poses"))
    if flat.shape[1] != 16:
        raise ValueError(f"{poses_path}: each line must hold 16 numbers, found {flat.shape[1]}")
    if len(flat) != len(images):
        raise ValueError(f"{poses_path} has {len(flat)} poses but {root / 'images'} has "
                         f"{len(images)} images")
    poses = flat.reshape(-1, 4, 4)
    depth_paths = None
    if (root / "depth").is_dir():
        depth_paths = [_matching(p, root / "depth", (".png",)) for p in images]
        lacking = {p.stem: ["depth"] for p, d in zip(images, depth_paths) if d is None}
        _leave_out(root, len(images), lacking, [str(root / "depth" / f"{n}.png") for n in lacking],
                   "image, depth, pose", strict)
        keep = [i for i, d in enumerate(depth_paths) if d is not None]
        images, poses, depth_paths = [images[i] for i in keep], poses[keep], [depth_paths[i] for i in keep]
    if intrinsics is not None:
        K = np.asarray(intrinsics, np.float64)
    elif (root / "K.txt").is_file():
        K = _load_intrinsics(root / "K.txt")
    else:
        raise FileNotFoundError(f"{root / 'K.txt'} not found: write the camera's 3x3 K there, or pass "
                                "--intrinsics FILE or --fx --fy --cx --cy")
    return Sequence(
        root, "dvmvs", [p.stem for p in images], images, poses,
        np.repeat(K[None], len(images), 0), depth_paths, depth_scale, strict=strict,
    )


def _read_tum_list(path: Path, columns: int) -> list[tuple[float, list[str]]]:
    if not path.is_file():
        raise FileNotFoundError(f"TUM list not found: {path}")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != columns:
            raise ValueError(f"{path}:{number}: expected {columns} columns, got {len(parts)}")
        rows.append((float(parts[0]), parts[1:]))
    return rows


def quaternion_to_matrix(qx, qy, qz, qw) -> np.ndarray:
    """Rotation matrix of a (x, y, z, w) quaternion, normalised first."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"quaternion {q} has no direction")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_tum(root: Path, intrinsics=None, max_dt: float = 0.02, depth_scale: float = 5000.0) -> Sequence:
    """TUM RGB-D: rgb.txt, depth.txt, groundtruth.txt (t tx ty tz qx qy qz qw, camera-to-world).

    Each colour frame takes the nearest depth and ground-truth pose within `max_dt` seconds;
    colour frames without both are dropped. Depth is value / 5000. K comes from `intrinsics`,
    else K.txt in the folder, else the Freiburg camera named in the folder name.
    """
    if not (np.isfinite(max_dt) and max_dt > 0):
        raise ValueError(f"max_dt must be a number of seconds > 0, got {max_dt}")
    rgb = _read_tum_list(root / "rgb.txt", 2)
    has_depth = (root / "depth.txt").is_file()
    if not has_depth:  # predict needs no depth; evaluation says so when it needs it
        warnings.warn(f"{root}: no depth.txt: the sequence opens without depth maps", stacklevel=3)
    depth = _read_tum_list(root / "depth.txt", 2) if has_depth else []
    gt = _read_tum_list(root / "groundtruth.txt", 8)
    if not rgb or not gt:
        raise ValueError(f"{root}: rgb.txt or groundtruth.txt lists no entries")
    depth_t = np.array([t for t, _ in depth]) if depth else np.zeros(0)
    gt_t = np.array([t for t, _ in gt])
    names, images, depths, poses = [], [], [], []
    unmatched = {"pose": [], "depth": []}  # colour timestamps without one within max_dt
    for t, (rel,) in rgb:
        g = int(np.argmin(np.abs(gt_t - t)))
        if abs(gt_t[g] - t) > max_dt:
            unmatched["pose"].append(t)
            continue
        if depth:
            d = int(np.argmin(np.abs(depth_t - t)))
            if abs(depth_t[d] - t) > max_dt:
                unmatched["depth"].append(t)
                continue
            depths.append(root / depth[d][1][0])
        tx, ty, tz, qx, qy, qz, qw = map(float, gt[g][1])
        pose = np.eye(4)
        pose[:3, :3] = quaternion_to_matrix(qx, qy, qz, qw)
        pose[:3, 3] = (tx, ty, tz)
        names.append(f"{t:.6f}")
        images.append(root / rel)
        poses.append(pose)
    if not names:
        raise ValueError(f"{root}: no colour frame has a {'depth map and ' if depth else ''}pose within "
                         f"{max_dt:g} s (--max-dt)")
    lost = {part: times for part, times in unmatched.items() if times}
    if lost:
        said = "; ".join(f"{len(times)} without a {part} within {max_dt:g} s (first at "
                         f"{', '.join(f'{t:.6f}' for t in times[:3])}{' ...' if len(times) > 3 else ''})"
                         for part, times in lost.items())
        warnings.warn(f"{root}: left out {sum(map(len, lost.values()))} of {len(rgb)} colour frames: {said}; "
                      "a larger --max-dt (max_dt=) pairs them with farther timestamps", stacklevel=3)
    if intrinsics is not None:
        K = np.asarray(intrinsics, np.float64)
    elif (root / "K.txt").is_file():
        K = _load_intrinsics(root / "K.txt")
    else:
        # The folder's name as given: a symlinked folder resolves to another name (os.path.abspath
        # makes "." or "../x" absolute without following links).
        camera = next((c for c in TUM_INTRINSICS if c in Path(os.path.abspath(root)).name), None)
        if camera is None:
            raise ValueError(f"{root}: TUM intrinsics unknown: pass intrinsics=K, add K.txt, or "
                             f"name the folder after the camera ({', '.join(TUM_INTRINSICS)})")
        fx, fy, cx, cy = TUM_INTRINSICS[camera]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return Sequence(
        root, "tum", names, images, np.asarray(poses), np.repeat(K[None], len(names), 0),
        depths if depth else None, depth_scale,
    )


def _colmap_dir(root: Path) -> Path | None:
    for folder in (root, root / "sparse", root / "sparse" / "0"):
        if (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file():
            return folder
    return None


# COLMAP's perspective camera models: their parameter counts, and whether the first are
# (f, cx, cy) or (fx, fy, cx, cy); the rest are distortion coefficients, which must be zero.
COLMAP_PERSPECTIVE = {"SIMPLE_PINHOLE": (3, 1), "PINHOLE": (4, 2), "SIMPLE_RADIAL": (4, 1),
                      "RADIAL": (5, 1), "OPENCV": (8, 2), "FULL_OPENCV": (12, 2)}


def _colmap_camera(model: str, params: list[float], where: str) -> np.ndarray:
    """K of a COLMAP camera line's model and parameters: a perspective model without distortion
    (its coefficients all zero); fisheye models and distortion are refused."""
    if model not in COLMAP_PERSPECTIVE:
        raise ValueError(f"{where}: camera model {model} is not a perspective camera jaxmvd reads "
                         f"({', '.join(COLMAP_PERSPECTIVE)}); undistort the images first (colmap "
                         "image_undistorter gives PINHOLE cameras)")
    count, focals = COLMAP_PERSPECTIVE[model]
    if len(params) != count:
        raise ValueError(f"{where}: camera model {model} has {count} parameters, the line gives "
                         f"{len(params)}")
    if any(params[focals + 2:]):
        raise ValueError(f"{where}: camera model {model} has lens distortion {params[focals + 2:]}; "
                         "undistort the images first (colmap image_undistorter gives PINHOLE cameras)")
    fx, fy = (params[0], params[0]) if focals == 1 else (params[0], params[1])
    cx, cy = params[focals:focals + 2]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _numbers(parts: list[str], kind=float) -> list | None:
    """The tokens as numbers of `kind`, or None when one is not."""
    try:
        return [kind(p) for p in parts]
    except ValueError:
        return None


def _is_image_line(parts: list[str]) -> bool:
    """An images.txt image line by its shape: IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, with
    integer ids, a unit quaternion and a name that is not a number. A POINTS2D line (X Y
    POINT3D_ID triples) has a number where the name is."""
    if len(parts) < 10 or _numbers([parts[0], parts[8]], int) is None or _numbers(parts[9:10]) is not None:
        return False
    values = _numbers(parts[1:8])
    return values is not None and abs(np.linalg.norm(values[:4]) - 1.0) < 1e-3


def read_colmap(root: Path, depth_scale: float = 1000.0, strict: bool = False) -> Sequence:
    """COLMAP text model (cameras.txt, images.txt; world-to-camera quaternions) and images/.

    No depth (`depth_scale` is accepted and unused). COLMAP poses are up to an unknown scale
    unless the model was scaled to metres.
    """
    del depth_scale
    model = _colmap_dir(root)
    if model is None:
        raise FileNotFoundError(f"{root}: not a COLMAP text model: no cameras.txt and images.txt in it, "
                                "in sparse/ or in sparse/0 (a binary model: `colmap model_converter "
                                "--output_type TXT`)")
    cam_path, img_path = model / "cameras.txt", model / "images.txt"
    cameras = {}
    for number, line in enumerate(cam_path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        where = f"{cam_path}:{number}"
        numbers = _numbers(parts[2:])
        if len(parts) < 5 or _numbers(parts[:1], int) is None or numbers is None:
            raise ValueError(f"{where}: a camera line is CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., "
                             f"got {line!r}")
        cameras[int(parts[0])] = _colmap_camera(parts[1], numbers[2:], where)
    entries = []
    # images.txt holds an image line, then its POINTS2D line (which may be empty, or left out by
    # hand-written and filtered files): image lines are recognised by their shape, not position.
    expect_points = False
    for number, line in enumerate(img_path.read_text().splitlines(), 1):
        if line.startswith("#"):
            continue
        parts = line.split()
        if _is_image_line(parts):
            expect_points = True
        elif expect_points:  # the previous image's 2-D points (or their empty line)
            expect_points = False
            continue
        elif not parts:
            continue
        else:
            raise ValueError(f"{img_path}:{number}: not an image line (IMAGE_ID QW QX QY QZ TX TY TZ "
                             f"CAMERA_ID NAME, a unit quaternion): {line[:80]!r}")
        qw, qx, qy, qz, tx, ty, tz = map(float, parts[1:8])
        camera_id, name = int(parts[8]), " ".join(parts[9:])
        if camera_id not in cameras:
            raise ValueError(f"{img_path}: image {name} uses camera {camera_id}, not in {cam_path}")
        world_to_cam = np.eye(4)
        world_to_cam[:3, :3] = quaternion_to_matrix(qx, qy, qz, qw)
        world_to_cam[:3, 3] = (tx, ty, tz)
        entries.append((name, world_to_cam, cameras[camera_id]))
    entries.sort(key=lambda e: _natural_key(Path(e[0])))
    image_dir = root / "images"
    absent = [e[0] for e in entries if not (image_dir / e[0]).is_file()]
    _leave_out(root, len(entries), {name: ["image file"] for name in absent},
               [str(image_dir / name) for name in absent], f"an image in {image_dir}", strict)
    entries = [e for e in entries if e[0] not in set(absent)]
    images = [image_dir / e[0] for e in entries]
    poses = []
    for _, world_to_cam, _ in entries:
        rot, trans = world_to_cam[:3, :3], world_to_cam[:3, 3]
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rot.T, -rot.T @ trans
        poses.append(pose)
    seq = Sequence(
        root, "colmap", [Path(e[0]).stem for e in entries], images,
        np.asarray(poses).reshape(-1, 4, 4), np.asarray([e[2] for e in entries]).reshape(-1, 3, 3),
        strict=strict,
    )
    # A reconstruction is up to scale unless `jaxmvd poses` set its scale (its record says so).
    seq.units = "unknown (the reconstruction's units)"
    marker = root / "jaxmvd_poses.json"
    if marker.is_file():
        import json

        try:
            seq.units = str(json.loads(marker.read_text()).get("scale", seq.units))
        except ValueError:
            raise ValueError(f"{marker} (the record of `jaxmvd poses`) cannot be read: run it "
                             "again") from None
    return seq


DEMON_FILES = ("cam.txt", "poses.txt")


def _demon_views(root: Path) -> list[Path]:
    """The view images of a DeMoN / DPSNet pair folder: 0000.jpg, 0001.jpg, ... (or .png)."""
    views = re.compile(r"\d{4}\.(?:jpg|jpeg|png)", re.IGNORECASE)
    return sorted((p for p in root.iterdir() if views.fullmatch(p.name)), key=_natural_key)


def read_demon(root: Path, intrinsics=None, depth_scale: float = 1.0, strict: bool = False) -> Sequence:
    """A DeMoN two-view pair as DPSNet ships it: 0000.jpg, 0001.jpg (and more views), depth
    0000.npy, 0001.npy (float16 or float32; metres, or the reconstruction's units for the MVS
    split; 0 invalid), cam.txt (one 3x3 K) and poses.txt (one world-to-camera 3x4 [R|t] per
    view, 12 numbers a row, in view order). Opens as a sequence of those views, camera-to-world.
    Depth maps that are missing make the sequence depth-free only when all are (else an error
    naming the file)."""
    images = _demon_views(root)
    if len(images) < 2:
        raise FileNotFoundError(f"{root}: a DeMoN pair needs at least two views 0000.jpg, 0001.jpg; found "
                                f"{[p.name for p in images] or 'none'}")
    poses_path = root / "poses.txt"
    rows = np.atleast_2d(_read_numbers(poses_path, "poses (world-to-camera 3x4 rows)"))
    if rows.shape[1] != 12:
        raise ValueError(f"{poses_path}: each row must hold the 12 numbers of a world-to-camera 3x4 [R|t], "
                         f"found {rows.shape[1]}")
    if len(rows) != len(images):
        raise ValueError(f"{poses_path} has {len(rows)} pose rows but {root} has {len(images)} views "
                         f"({', '.join(p.name for p in images)})")
    cam_to_world = []
    for i, row in enumerate(rows):
        where = f"{poses_path} row {i + 1} (view {images[i].stem})"
        if not np.all(np.isfinite(row)):
            raise ValueError(f"{where}: pose has non-finite entries: {row}")
        world_to_cam = np.vstack([row.reshape(3, 4), [0, 0, 0, 1]])
        check_pose(world_to_cam, where)  # rigid as written, before inverting
        cam_to_world.append(np.linalg.inv(world_to_cam))
    if intrinsics is not None:
        K = np.asarray(intrinsics, np.float64)
    else:
        K = _load_matrix(root / "cam.txt", (3, 3), "intrinsics (a 3x3 K)")
    depths = [root / f"{p.stem}.npy" for p in images]
    present = [d.is_file() for d in depths]
    if any(present) and not all(present):
        missing = [str(d) for d, ok in zip(depths, present) if not ok]
        raise FileNotFoundError(f"{root}: depth file(s) missing: {', '.join(missing)}")
    return Sequence(root, "demon", [p.stem for p in images], images, np.asarray(cam_to_world),
                    np.repeat(K[None], len(images), 0), depths if all(present) else None, depth_scale,
                    strict=strict)


def detect_format(root: Path) -> str:
    """The layout of a sequence folder (one of FORMATS)."""
    if all((root / f).is_file() for f in DEMON_FILES) and _demon_views(root):
        return "demon"
    # ScanNet: pose/N.txt (intrinsic/ may be replaced by --intrinsics); 7-Scenes' subfolders hold frame-N.*
    if all((root / d).is_dir() for d in ("color", "pose")) and (
            (root / "intrinsic").is_dir() or any(re.fullmatch(r"\d+\.txt", p.name)
                                                 for p in (root / "pose").iterdir())):
        return "scannet"
    if (root / "poses.txt").is_file() and (root / "images").is_dir():  # K.txt, or --intrinsics
        return "dvmvs"
    if (root / "rgb.txt").is_file() and (root / "groundtruth.txt").is_file():
        return "tum"
    if _colmap_dir(root) is not None:
        return "colmap"
    if any(root.glob("frame-*.pose.txt")) or any((root / "pose").glob("frame-*.pose.txt")):
        return "7scenes"
    images = [p for p in root.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    if len(images) >= 2:
        raise ValueError(f"{root} holds {len(images)} images but no poses: run `jaxmvd poses {root} --out "
                         "SEQ` (structure from motion) and use SEQ, or `jaxmvd predict ... --poses sfm`, "
                         "which runs it")
    raise ValueError(
        f"{root}: unknown sequence layout. Expected one of: ScanNet (color/ depth/ pose/ "
        f"intrinsic/), 7-Scenes (frame-NNNNNN.pose.txt ...), DeepVideoMVS (images/ K.txt "
        f"poses.txt), TUM (rgb.txt groundtruth.txt), COLMAP (cameras.txt images.txt), DeMoN / DPSNet "
        f"pairs (0000.jpg 0001.jpg cam.txt poses.txt)"
    )


def load_intrinsics(source) -> np.ndarray:
    """A 3x3 K from a matrix, a (fx, fy, cx, cy) tuple or a text file (3x3, ScanNet 4x4, or
    the four numbers fx fy cx cy)."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        values = _read_numbers(path, "intrinsics")
        if values.size == 4:
            source = values.ravel()
        else:
            return _load_intrinsics(path)
    values = np.asarray(source, np.float64)
    if values.shape == (4,):
        fx, fy, cx, cy = values
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    if values.shape != (3, 3):
        raise ValueError(f"intrinsics must be 3x3 or (fx, fy, cx, cy), got shape {values.shape}")
    return values


def open_sequence(path, format: str = "auto", *, intrinsics=None,  # noqa: A002 (public API name)
                  pose_convention: str = "cam_to_world", depth_scale: float | None = None,
                  depth_intrinsics=None, strict: bool = False, max_dt: float | None = None,
                  **kwargs) -> Sequence:
    """Open a posed sequence folder; `format` is "auto" or one of FORMATS.

    Overrides for a user's own data: `intrinsics` (3x3, (fx, fy, cx, cy) or a file) for every
    frame; `pose_convention` "world_to_cam" when the pose files hold world-to-camera matrices;
    `depth_scale` (depth file values per metre; the layout's default otherwise);
    `depth_intrinsics` ("scaled", a 3x3 K or a file). Frames that lack a file, or whose pose has
    non-finite entries, are left out with a warning; `strict=True` makes either an error.
    `max_dt`: TUM's largest time (s) between a colour frame and its depth and pose (default
    0.02; other layouts ignore it). Extra keyword arguments go to the reader.
    """
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"sequence folder not found: {root}")
    fmt = detect_format(root) if format == "auto" else format
    readers = {
        "scannet": read_scannet, "7scenes": read_7scenes, "dvmvs": read_dvmvs,
        "tum": read_tum, "colmap": read_colmap, "demon": read_demon,
    }
    if fmt not in readers:
        raise ValueError(f"unknown format {fmt!r}; use 'auto' or one of {FORMATS}")
    K = None if intrinsics is None else load_intrinsics(intrinsics)
    if K is not None and fmt in ("7scenes", "tum", "dvmvs", "scannet", "demon"):
        kwargs["intrinsics"] = K  # these readers would otherwise refuse or guess
    if depth_scale is not None:
        kwargs["depth_scale"] = float(depth_scale)
    if fmt != "tum":  # TUM associates colour, depth and poses by time: unmatched frames are dropped
        kwargs["strict"] = strict
    elif max_dt is not None:
        kwargs["max_dt"] = float(max_dt)
    seq = readers[fmt](root, **kwargs)
    if depth_intrinsics is not None and str(depth_intrinsics) != "scaled":
        depth_intrinsics = load_intrinsics(depth_intrinsics)
    if K is not None or pose_convention != "cam_to_world" or depth_intrinsics is not None:
        seq = seq.with_overrides(intrinsics=K, pose_convention=pose_convention,
                                 depth_intrinsics=depth_intrinsics)
    return seq
