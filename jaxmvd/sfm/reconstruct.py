"""Camera poses from images alone, by COLMAP's incremental structure from motion (pycolmap):
SIFT features, sequential (or, for few frames, exhaustive) matching with geometric verification,
incremental mapping and bundle adjustment. jaxmvd writes no solver of its own here.

`reconstruct_sequence(SOURCE, SEQ)` writes SEQ as a COLMAP text model that every command opens
(`jaxmvd.data.readers.read_colmap`):

    SEQ/images/NAME            the frames used (copied from the folder, or decoded from the video)
    SEQ/sparse/0/*.txt         cameras, images (poses of the registered frames), points3D
    SEQ/jaxmvd_poses.json      what was done: frames chosen, left out (not registered), the
                               camera (given or estimated), the scale ("unknown", or how it was set)
    SEQ/colmap/database.db     COLMAP's features and matches (kept for a rerun with other options)

The poses come in the reconstruction's units: jaxmvd's refinement is scale-free, so depth and
sigma come out in those units too, unless the scale is set from two frames a known distance
apart (`scale_from`) or from a metric depth map of one frame (`scale_depth`).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from jaxmvd.sfm.frames import MIN_MOTION, choose_moving, image_files, is_video, motion, video_frames

MARKER = "jaxmvd_poses.json"
MIN_FRAMES = 2  # an initial pair (a DeMoN pair is a two-view reconstruction)
# A frame with fewer SIFT keypoints than this sees no texture (a white wall, a lens cap).
MIN_KEYPOINTS = 100
EXHAUSTIVE_UP_TO = 40  # frames: every pair is matched (cheap, and robust to a reordered folder)


@dataclass
class PosesSettings:
    every: int | None = None  # keep every N-th frame; None: every image of a folder, motion for a video
    min_motion: float | None = None  # keep frames this far apart (share of the width); None: see `every`
    intrinsics: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy at the images' size
    overlap: int = 20  # sequential matching: each frame with this many next ones (and quadratic ones)
    max_features: int = 2048
    max_image_size: int = 1024  # SIFT on images downscaled to this longest side
    num_threads: int = -1  # all cores
    keep_largest: bool = False  # a reconstruction split in parts: keep the largest (else an error)
    scale_from: tuple[str, str, float] | None = None  # (frame A, frame B, metres between their cameras)
    scale_depth: tuple[str, str] | None = None  # (frame, metric depth file: 16-bit PNG mm or .npy m)
    extra: dict = field(default_factory=dict)


def _require_pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise ValueError("poses from images need pycolmap: pip install 'jaxmvd[sfm]' (or pycolmap)") from None
    return pycolmap


def collect_frames(source: Path, images_dir: Path, s: PosesSettings, log=print) -> list[str]:
    """Write the frames to use into `images_dir` and return their names (file names). A folder's
    images are copied as they are; a video's chosen frames are written as JPEG (quality 95)."""
    source = Path(source)
    images_dir.mkdir(parents=True, exist_ok=True)
    if is_video(source):
        every = s.every
        min_motion = s.min_motion if s.min_motion is not None else (None if every else MIN_MOTION)
        names, count, last, largest = [], 0, None, 0.0
        for index, image in video_frames(source):
            count += 1
            if every is not None:
                keep = index % every == 0
            elif last is None:
                keep = True
            else:
                m = motion(last, image)
                largest = max(largest, m)
                keep = m >= min_motion
            if keep:
                name = f"frame-{index:06d}.jpg"
                if not cv2.imwrite(str(images_dir / name), image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95]):
                    raise OSError(f"cannot write {images_dir / name}")
                names.append(name)
                last = image
        how = f"every {every}" if every else f"those that moved {min_motion:.1%} of the width from the last"
        log(f"{source}: {count} video frames, {len(names)} kept ({how})")
        if len(names) < MIN_FRAMES and every is None and count >= MIN_FRAMES:
            raise ValueError(f"{source}: the camera hardly moves: of {count} frames only {len(names)} "
                             f"moved {min_motion:.1%} of the image width from the last kept one (the largest "
                             f"motion was {largest:.2%}); a static camera gives no parallax. Film while "
                             "moving sideways, or pass --every N")
        return names
    if not source.is_dir():
        raise FileNotFoundError(f"{source} is neither a folder of images nor a video file "
                                f"({', '.join(sorted({'.mp4', '.mov', '.avi', '.mkv'}))} ...)")
    names = collect_frames_in_place(source, s)
    for name in names:
        shutil.copy2(source / name, images_dir / name)
    return names


def collect_frames_in_place(folder: Path, s: PosesSettings) -> list[str]:
    """The names of a folder's images that `collect_frames` would choose, used where they are."""
    files = image_files(folder)
    if s.every:
        files = files[::s.every]
    if s.min_motion is not None and files:
        frames = ((i, cv2.imread(str(p))[:, :, ::-1]) for i, p in enumerate(files))
        kept, _ = choose_moving(frames, s.min_motion)
        files = [files[i] for i in kept]
    return [p.name for p in files]


def _check_frames(names: list[str], source: Path) -> None:
    if len(names) < MIN_FRAMES:
        raise ValueError(f"{source}: {len(names)} frame(s); structure from motion needs at least "
                         f"{MIN_FRAMES} views of the scene from different places")


def _static(images_dir: Path, names: list[str]) -> float:
    """The largest motion (share of the width) between the first frame and any other: ~0 when
    every frame shows the same view."""
    first = cv2.imread(str(images_dir / names[0]))[:, :, ::-1]
    step = max(1, len(names) // 8)
    others = names[1::step] or names[1:]
    return max(motion(first, cv2.imread(str(images_dir / n))[:, :, ::-1]) for n in others)


def _camera(s: PosesSettings):
    """(camera model, params string or '', given) for COLMAP's reader: the user's K as a fixed
    PINHOLE, else SIMPLE_PINHOLE (one focal length, principal point at the centre) refined."""
    if s.intrinsics is not None:
        fx, fy, cx, cy = s.intrinsics
        return "PINHOLE", f"{fx},{fy},{cx},{cy}", True
    return "SIMPLE_PINHOLE", "", False


def run_colmap(images_dir: Path, names: list[str], work: Path, s: PosesSettings, log=print) -> dict:
    """Features, matches and incremental mapping; returns {"models": [[names], ...] largest
    first, "reconstruction": the largest model, "keypoints": {name: count}, "seconds": {...}}."""
    pycolmap = _require_pycolmap()
    work.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    database.unlink(missing_ok=True)  # features of another run would mix with these
    seconds = {}
    model, params, given = _camera(s)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    if params:
        reader.camera_params = params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = s.num_threads
    extraction.max_image_size = s.max_image_size
    extraction.sift.max_num_features = s.max_features
    if len(names) <= EXHAUSTIVE_UP_TO:
        # Few low-texture frames: affine-adapted, domain-size-pooled SIFT registered every frame of
        # a 20-frame HoloLens set for 4 of 4 mapper seeds, plain SIFT for 1 to 3. On long
        # sequences the overlap makes up for it, and plain SIFT is about twice as fast.
        extraction.sift.estimate_affine_shape = True
        extraction.sift.domain_size_pooling = True
    t = time.perf_counter()
    pycolmap.extract_features(database, images_dir, image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    seconds["features"] = time.perf_counter() - t
    db = pycolmap.Database.open(database)
    try:
        keypoints = {im.name: db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()}
    finally:
        db.close()
    bare = [n for n in names if keypoints.get(n, 0) < MIN_KEYPOINTS]
    if len(bare) > len(names) - MIN_FRAMES:
        raise ValueError(f"{images_dir}: {len(bare)} of {len(names)} frames have fewer than "
                         f"{MIN_KEYPOINTS} SIFT features (e.g. {', '.join(bare[:3])}: "
                         f"{keypoints.get(bare[0], 0)}): no texture to match (a blank wall, a covered lens, "
                         "motion blur)")
    t = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = s.num_threads
    if len(names) <= EXHAUSTIVE_UP_TO:
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = s.overlap
        pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                  device=pycolmap.Device.cpu)
    seconds["matching"] = time.perf_counter() - t
    t = time.perf_counter()
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = s.num_threads
    options.min_model_size = MIN_FRAMES
    options.random_seed = 0  # the same images give the same reconstruction
    # Register a frame from 15 inlier 2D-3D matches (COLMAP: 30) and start from 50 (100): more of a
    # low-texture sequence's frames join one model (the HoloLens sample: 173 of 200 against 127).
    options.mapper.abs_pose_min_num_inliers = 15
    options.mapper.init_min_num_inliers = 50
    if len(names) == 2:
        # A pair: its tracks all have two views (COLMAP ignores those by default), and its one
        # initial pair must be taken at DeMoN's SUN3D baselines (median 0.18 m at 2.3 m: about 4.5
        # degrees of triangulation angle, where COLMAP asks 16 to start and 1.5 to keep a point).
        options.triangulation.ignore_two_view_tracks = False
        options.mapper.init_min_tri_angle = 1.0
        options.mapper.filter_min_tri_angle = 0.5
        options.triangulation.min_angle = 0.5
    # Global bundle adjustment less often and shorter (COLMAP: after 10 % more frames or points,
    # 50 iterations): 7-Scenes RedKitchen's 500 frames in 0.92 s each instead of 2.6, ATE 0.75 %
    # of the path either way (docs/results/sfm.md).
    options.ba_global_frames_ratio = 1.4
    options.ba_global_points_ratio = 1.4
    options.ba_global_max_num_iterations = 25
    options.ba_local_max_num_iterations = 15
    options.ba_global_max_refinements = 2
    if given:  # the user's K is trusted: bundle adjustment refines poses and points only
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
    sparse = work / "sparse"
    shutil.rmtree(sparse, ignore_errors=True)
    sparse.mkdir()
    models = pycolmap.incremental_mapping(database, images_dir, sparse, options)
    seconds["mapping"] = time.perf_counter() - t
    if not models:
        raise ValueError(f"{images_dir}: no reconstruction: no pair of the {len(names)} frames could start "
                         "one (too little motion between them, or too few matches)")
    largest = max(models.values(), key=lambda rec: rec.num_reg_images())
    # COLMAP keeps earlier, smaller attempts beside the final model: a part is the frames of a
    # model that no larger one registered; only those make a real split.
    parts, seen = [], set()
    for frames in sorted(({im.name for im in rec.images.values()} for rec in models.values()), key=len,
                         reverse=True):
        if frames - seen:
            parts.append(sorted(frames - seen, key=names.index))
            seen |= frames
    return {"reconstruction": largest, "models": parts, "keypoints": keypoints, "seconds": seconds,
            "camera_given": given}


def _cam_to_world(image) -> np.ndarray:
    rigid = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    world_to_cam = np.eye(4)
    world_to_cam[:3] = np.asarray(rigid.matrix())
    return np.linalg.inv(world_to_cam)


def registered_poses(rec) -> dict[str, np.ndarray]:
    """{image name: camera-to-world 4x4} of a pycolmap reconstruction's registered images."""
    return {image.name: _cam_to_world(image) for image in rec.images.values() if image.has_pose}


def _ranges(names: list[str], order: list[str]) -> str:
    """Names as runs in `order`: "a..c (3), f"."""
    index = sorted(order.index(n) for n in names)
    runs, start = [], None
    for i, j in zip(index, index[1:] + [None]):
        start = i if start is None else start
        if j != i + 1:
            runs.append(f"{order[start]}..{order[i]} ({i - start + 1})" if i > start else order[i])
            start = None
    return ", ".join(runs)


def scale_from_cameras(poses: dict[str, np.ndarray], a: str, b: str, metres: float) -> float:
    """The factor that puts frames `a` and `b`'s cameras `metres` apart."""
    for name in (a, b):
        if name not in poses:
            raise ValueError(f"--scale-from: frame {name!r} is not among the registered frames "
                             f"({', '.join(sorted(poses)[:5])} ...)")
    dist = float(np.linalg.norm(poses[a][:3, 3] - poses[b][:3, 3]))
    if not dist > 0 or not metres > 0:
        raise ValueError(f"--scale-from {a} {b} {metres}: the cameras are {dist:g} apart in the "
                         "reconstruction; give two frames at different places and a distance > 0")
    return metres / dist


def scale_from_depth(rec, frame: str, depth_path: Path) -> float:
    """The factor that best puts the reconstruction's points seen in `frame` at the metric depth
    of `depth_path` (16-bit PNG in millimetres, or .npy in metres): the median ratio."""
    from jaxmvd.data.sequence import read_depth

    image = next((im for im in rec.images.values() if im.name == frame or Path(im.name).stem == frame), None)
    if image is None:
        raise ValueError(f"--scale-depth: frame {frame!r} is not registered")
    depth = read_depth(Path(depth_path), 1.0 if Path(depth_path).suffix == ".npy" else 1000.0)
    camera = rec.cameras[image.camera_id]
    world_to_cam = np.linalg.inv(_cam_to_world(image))
    ratios = []
    for point in image.points2D:
        if not point.has_point3D():
            continue
        xyz = rec.points3D[point.point3D_id].xyz
        z = (world_to_cam[:3, :3] @ xyz + world_to_cam[:3, 3])[2]
        u, v = point.xy * np.array([depth.shape[1] / camera.width, depth.shape[0] / camera.height])
        row, col = int(round(v)), int(round(u))
        if z > 0 and 0 <= row < depth.shape[0] and 0 <= col < depth.shape[1] and depth[row, col] > 0:
            ratios.append(depth[row, col] / z)
    if len(ratios) < 10:
        raise ValueError(f"--scale-depth: only {len(ratios)} of frame {frame}'s reconstructed points have "
                         f"a depth in {depth_path}: too few to set the scale")
    return float(np.median(ratios))


def write_model(rec, out: Path, scale: float = 1.0) -> Path:
    """The reconstruction as COLMAP text in OUT/sparse/0, its translations and points times
    `scale`."""
    import pycolmap

    model_dir = out / "sparse" / "0"
    shutil.rmtree(model_dir, ignore_errors=True)
    model_dir.mkdir(parents=True)
    if scale != 1.0:
        rec = pycolmap.Reconstruction(rec)
        rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(), np.zeros(3)))
    rec.write_text(str(model_dir))
    return model_dir


def reconstruct_sequence(source, out, s: PosesSettings | None = None, log=print) -> dict:
    """Poses for the frames of `source` (a folder of images or a video), written to `out` as a
    sequence (module docstring); returns the record also written to OUT/jaxmvd_poses.json."""
    s = s or PosesSettings()
    source, out = Path(source), Path(out)
    if out.resolve() == source.resolve():
        raise ValueError(f"--out {out} is the source itself: give the sequence a folder of its own (the "
                         "images then go to OUT/images), or give OUT/images as the source to use them in "
                         "place")
    _require_pycolmap()
    t0 = time.perf_counter()
    images_dir = out / "images"
    in_place = images_dir.resolve() == source.resolve()  # `poses SEQ/images --out SEQ`: used as they are
    if in_place:
        names = collect_frames_in_place(source, s)
    else:
        if images_dir.exists():
            if not (out / MARKER).is_file():
                raise ValueError(f"{images_dir} exists and was not written by `jaxmvd poses`: nothing of "
                                 "yours is replaced; choose another --out (or give that folder as the "
                                 "source)")
            shutil.rmtree(images_dir)  # our own last run's frames: the frames chosen now, not a mix
        out.mkdir(parents=True, exist_ok=True)
        # Marked as ours before any frame is written, so that a rerun after a failure may replace them.
        (out / MARKER).write_text(json.dumps({"source": str(source), "status": "incomplete"}) + "\n")
        names = collect_frames(source, images_dir, s, log)
    _check_frames(names, source)
    if _static(images_dir, names) < 0.002:
        raise ValueError(f"{source}: all {len(names)} frames show the same view (they move less than 0.2 % "
                         "of the width from the first): a static camera gives no parallax, and poses need it")
    seconds = {"frames": time.perf_counter() - t0}
    result = run_colmap(images_dir, names, out / "colmap", s, log)
    seconds.update(result["seconds"])
    rec, models = result["reconstruction"], result["models"]
    if len(models) > 1:
        said = "; ".join(f"part {i + 1}: {_ranges(m, names)}" for i, m in enumerate(models))
        if not s.keep_largest:
            raise ValueError(f"{source}: the reconstruction split into {len(models)} parts that share no "
                             f"frame, so their poses are in different frames and scales ({said}). Film the "
                             "gap again with more overlap, or pass --keep-largest to use part 1 alone")
        log(f"the reconstruction split into {len(models)} parts ({said}); keeping part 1 (--keep-largest)")
    poses = registered_poses(rec)
    scale, scale_note = 1.0, "unknown (the reconstruction's units)"
    if s.scale_from is not None:
        a, b, metres = s.scale_from
        by_stem = {Path(n).stem: n for n in poses}
        scale = scale_from_cameras(poses, by_stem.get(a, a), by_stem.get(b, b), float(metres))
        scale_note = f"metres (frames {a} and {b} set {metres:g} m apart)"
    elif s.scale_depth is not None:
        frame, depth_file = s.scale_depth
        scale = scale_from_depth(rec, frame, depth_file)
        scale_note = f"metres (the metric depth {depth_file} of frame {frame})"
    write_model(rec, out, scale)
    camera = next(iter(rec.cameras.values()))
    K = np.asarray(camera.calibration_matrix())
    unregistered = [n for n in names if n not in poses]
    record = {
        "source": str(source), "frames": names, "registered": sorted(poses, key=names.index),
        "unregistered": unregistered, "registration_rate": len(poses) / len(names),
        "models": [len(m) for m in models],
        "camera": {"model": camera.model.name if hasattr(camera.model, "name") else str(camera.model),
                   "K": K.tolist(), "width": camera.width, "height": camera.height,
                   "given": result["camera_given"],
                   "note": ("given (--intrinsics / --fx ...; kept fixed)" if result["camera_given"] else
                            "estimated by the reconstruction (one focal length, principal point at the "
                            "centre; docs/results/sfm.md: how far off it was on sequences with a known K)")},
        "scale": scale_note, "scale_factor": scale, "points": rec.num_points3D(),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "seconds": {**seconds, "total": time.perf_counter() - t0},
        "settings": {k: v for k, v in asdict(s).items() if k != "extra"},
    }
    (out / MARKER).write_text(json.dumps(record, indent=2, default=str) + "\n")
    if unregistered:
        log(f"left out {len(unregistered)} frame(s) the reconstruction could not register: "
            f"{_ranges(unregistered, names)}")
    log(f"{out}: {len(poses)} of {len(names)} frames registered, {rec.num_points3D()} points, "
        f"{record['mean_reprojection_error_px']:.2f} px reprojection error; camera "
        f"{'given' if result['camera_given'] else 'estimated'} fx {K[0, 0]:.1f} fy {K[1, 1]:.1f}; scale "
        f"{scale_note}; {record['seconds']['total']:.0f} s")
    return record
