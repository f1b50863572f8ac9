"""Procedural posed RGB-D scenes with exact depth, poses and flow (tests, flow and DRN pre-training).

A room (an axis-aligned box seen from inside) holds random spheres and boxes; every surface
carries a multi-octave 3-D value-noise colour texture, so flow and photometric checks have
texture everywhere, or, given photographs (`textures`), a photograph projected along the
surface's dominant axis (planar on walls and box faces, triplanar on spheres) with Lambertian
shading: scenes that look like the training images' world but have exact depth. Cameras
follow smooth random trajectories inside the room, looking at a slowly moving target. Images
are ray-cast (NumPy), so depth is exact z-depth.
World axes: y points down (as the OpenCV camera's y when the camera is upright).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxmvd.data.sequence import Frame, RescaledSequence, check_pose
from jaxmvd.geometry.host import pixel_rays

ROOM_HALF_EXTENT = np.array([2.5, 1.4, 2.5])


def look_at(centre: np.ndarray, target: np.ndarray, down=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at `centre` looking at `target`, y towards `down`."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(np.asarray(down, np.float64), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = centre
    return pose


def _hash(ix, iy, iz, seed):
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF) / 65535.0


def value_noise(points: np.ndarray, frequency: float, seed: int) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1] (trilinear over a hashed integer lattice)."""
    p = points * frequency
    base = np.floor(p).astype(np.int64)
    frac = p - base
    frac = frac * frac * (3 - 2 * frac)  # smoothstep: C1-continuous texture
    out = np.zeros(points.shape[:-1])
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (
                    (frac[..., 0] if dx else 1 - frac[..., 0])
                    * (frac[..., 1] if dy else 1 - frac[..., 1])
                    * (frac[..., 2] if dz else 1 - frac[..., 2])
                )
                out += w * _hash(base[..., 0] + dx, base[..., 1] + dy, base[..., 2] + dz, seed)
    return out


@dataclass
class SyntheticScene:
    """A random textured room with objects. Build with `SyntheticScene.random(seed)`."""

    spheres: list[tuple[np.ndarray, float]] = field(default_factory=list)
    boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    seed: int = 0
    # Photographs (uint8 [H, W, 3]) the surfaces are textured with; (): value noise.
    textures: tuple[np.ndarray, ...] = ()

    @classmethod
    def random(cls, seed: int = 0, num_spheres: int = 3, num_boxes: int = 3,
               textures: tuple[np.ndarray, ...] = ()) -> SyntheticScene:
        rng = np.random.default_rng(seed)
        spheres = [
            (rng.uniform(-1, 1, 3) * (ROOM_HALF_EXTENT - 0.7), float(rng.uniform(0.2, 0.5)))
            for _ in range(num_spheres)
        ]
        boxes = []
        for _ in range(num_boxes):
            centre = rng.uniform(-1, 1, 3) * (ROOM_HALF_EXTENT - 0.7)
            half = rng.uniform(0.15, 0.45, 3)
            boxes.append((centre - half, centre + half))
        return cls(spheres, boxes, seed, tuple(textures))

    def _dominant_axis(self, points: np.ndarray, surface: np.ndarray) -> np.ndarray:
        """Per hit point, the world axis its surface faces along (0, 1, 2)."""
        axis = surface % 3  # walls: ids 0-5
        for i, (centre, _) in enumerate(self.spheres):
            on = surface == 10 + i
            axis = np.where(on, np.argmax(np.abs(points - centre), axis=-1), axis)
        for i, (lo, hi) in enumerate(self.boxes):
            on = surface == 100 + i
            face = np.argmin(np.minimum(np.abs(points - lo), np.abs(points - hi)), axis=-1)
            axis = np.where(on, face, axis)
        return axis

    def _shading(self, points: np.ndarray, surface: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """Lambertian shading in [0.55, 1] under one fixed light (view-independent, so the
        photo-consistency that flow relies on holds)."""
        light = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
        normal = np.eye(3)[axis]  # planar faces: the axis; the sign does not matter below
        for i, (centre, radius) in enumerate(self.spheres):
            on = surface == 10 + i
            normal = np.where(on[:, None], (points - centre) / radius, normal)
        return 0.55 + 0.45 * np.abs(normal @ light)

    def _photo_colour(self, points: np.ndarray, surface: np.ndarray) -> np.ndarray:
        """[N, 3] colour in [0, 1]: each surface one photograph, at its own scale and offset,
        projected along the point's dominant axis, mirrored-repeat tiled, sampled bilinearly."""
        axis = self._dominant_axis(points, surface)
        u = np.where(axis == 0, points[:, 2], points[:, 0])
        v = np.where(axis == 1, points[:, 2], points[:, 1])
        colour = np.zeros((len(points), 3))
        for sid in np.unique(surface):
            on = surface == sid
            rng = np.random.default_rng([self.seed, int(sid)])
            texture = self.textures[rng.integers(len(self.textures))].astype(np.float64) / 255.0
            th, tw = texture.shape[:2]
            metres = rng.uniform(0.8, 2.5)  # the photograph's width on the surface
            x = u[on] / metres * tw + rng.uniform(0, tw)
            y = v[on] / metres * tw + rng.uniform(0, th)
            colour[on] = _bilinear_mirrored(texture, y, x)
        return colour * self._shading(points, surface, axis)[:, None]

    def intersect(self, origin: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameter t of the first hit and its surface id, for rays origin + t * d."""
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / directions
            exits = np.where(directions > 0, ROOM_HALF_EXTENT, -ROOM_HALF_EXTENT)
            t_room = (exits - origin) * inv
            t_room = np.where(np.isfinite(t_room), t_room, np.inf)
        rows, axis = np.arange(len(directions)), np.argmin(t_room, axis=-1)
        best = t_room[rows, axis]
        surface = axis + 3 * (directions[rows, axis] > 0)  # one id per wall
        for i, (centre, radius) in enumerate(self.spheres):
            oc = origin - centre
            b = directions @ oc
            a = np.sum(directions * directions, axis=-1)
            disc = b * b - a * (oc @ oc - radius * radius)
            hit_t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
            closer = (hit_t > 1e-4) & (hit_t < best)
            best = np.where(closer, hit_t, best)
            surface = np.where(closer, 10 + i, surface)
        for i, (lo, hi) in enumerate(self.boxes):
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - origin) * inv, (hi - origin) * inv
            t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
            t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
            closer = (t_near <= t_far) & (t_near > 1e-4) & (t_near < best)
            best = np.where(closer, t_near, best)
            surface = np.where(closer, 100 + i, surface)
        return best, surface

    def render(self, cam_to_world: np.ndarray, K: np.ndarray, size: tuple[int, int]):
        """(uint8 RGB [H, W, 3], float32 z-depth [H, W]) seen by a camera inside the room."""
        height, width = size
        rays_cam = pixel_rays(K, height, width).reshape(-1, 3)
        directions = rays_cam @ cam_to_world[:3, :3].T  # camera z = 1, so t is z-depth
        origin = cam_to_world[:3, 3]
        t, surface = self.intersect(origin, directions)
        points = origin + t[:, None] * directions
        if self.textures:
            image = np.clip(255.0 * self._photo_colour(points, surface), 0, 255).astype(np.uint8)
            return image.reshape(height, width, 3), t.reshape(height, width).astype(np.float32)
        colour = np.zeros((len(t), 3))
        for c in range(3):
            colour[:, c] = (
                0.5 * value_noise(points, 4.0, self.seed * 7 + c)
                + 0.3 * value_noise(points, 11.0, self.seed * 7 + c + 3)
                + 0.2 * value_noise(points, 27.0, self.seed * 7 + c + 5)
            )
        tint = 0.55 + 0.45 * np.stack(
            [np.sin(surface * 1.7 + k) * 0.5 + 0.5 for k in (0.0, 2.1, 4.2)], axis=-1
        )
        image = np.clip(255.0 * colour * tint * 1.3, 0, 255).astype(np.uint8)
        return image.reshape(height, width, 3), t.reshape(height, width).astype(np.float32)


def _bilinear_mirrored(image: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """image [H, W, C] at real pixel coordinates (y, x), tiled by mirrored repetition."""
    h, w = image.shape[:2]

    def mirror(i, n):
        i = np.mod(i, 2 * n)
        return np.where(i < n, i, 2 * n - 1 - i)

    y0, x0 = np.floor(y), np.floor(x)
    fy, fx = (y - y0)[:, None], (x - x0)[:, None]
    y0, x0 = y0.astype(np.int64), x0.astype(np.int64)
    ya, yb, xa, xb = mirror(y0, h), mirror(y0 + 1, h), mirror(x0, w), mirror(x0 + 1, w)
    top = image[ya, xa] * (1 - fx) + image[ya, xb] * fx
    bottom = image[yb, xa] * (1 - fx) + image[yb, xb] * fx
    return top * (1 - fy) + bottom * fy


def load_textures(spec: str, count: int = 48, longest: int = 320) -> tuple[np.ndarray, ...]:
    """Up to `count` photographs, evenly spaced over the frames of `spec` (frame ranges,
    "SEQ:START:STOP[:STRIDE],..."), each resized so that its longest side is `longest`: the
    textures of `SyntheticScene` (draw them from training frames only)."""
    import cv2

    from jaxmvd.data.catalog import open_named
    from jaxmvd.data.keyframes import parse_ranges

    picks = []
    for r in parse_ranges(spec):
        sequence, _ = open_named(r.sequence)
        stop = len(sequence) if r.stop < 0 else min(r.stop, len(sequence))
        picks += [(sequence, i) for i in range(max(r.start, 0), stop, r.stride)]
    if not picks:
        raise ValueError(f"textures {spec!r}: no frames")
    out = []
    for k in np.unique(np.linspace(0, len(picks) - 1, min(count, len(picks))).astype(int)):
        sequence, i = picks[k]
        image = sequence[i].image
        scale = longest / max(image.shape[:2])
        size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
        out.append(cv2.resize(image, size, interpolation=cv2.INTER_AREA))
    return tuple(out)


def random_trajectory(num_frames: int, seed: int = 0, step: float = 0.04) -> np.ndarray:
    """[N, 4, 4] smooth camera-to-world poses: a sum of sinusoids for the centre, a slowly
    moving look-at target; about `step` metres between consecutive frames."""
    rng = np.random.default_rng(seed + 1000)
    t = np.arange(num_frames) * step
    freqs = rng.uniform(0.5, 1.5, (3, 3))
    phases = rng.uniform(0, 2 * np.pi, (3, 3))
    amps = rng.uniform(0.3, 0.6, (3, 3)) * np.array([[1.0], [0.4], [1.0]])
    centre = np.sum(amps[None] * np.sin(freqs[None] * t[:, None, None] + phases[None]), axis=-1)
    centre = np.clip(centre, -(ROOM_HALF_EXTENT - 0.9), ROOM_HALF_EXTENT - 0.9)
    heading = rng.uniform(0, 2 * np.pi) + 0.8 * np.sin(0.7 * t)
    target = np.stack([2.0 * np.cos(heading), 0.3 * np.sin(1.3 * t), 2.0 * np.sin(heading)], axis=-1)
    return np.stack([look_at(c, c + g) for c, g in zip(centre, target)])


class SyntheticSequence:
    """A rendered sequence with the `Sequence` interface (len, seq[i] -> Frame, cam_to_world)."""

    format = "synthetic"

    def __init__(self, num_frames: int = 20, size=(240, 320), seed: int = 0, fov_deg: float = 60.0,
                 step: float = 0.04, textures: tuple[np.ndarray, ...] = ()):
        height, width = size
        focal = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
        self.K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
        self.size, self.seed = tuple(size), seed
        self.scene = SyntheticScene.random(seed, textures=textures)
        self.cam_to_world = random_trajectory(num_frames, seed, step)
        for i, pose in enumerate(self.cam_to_world):
            check_pose(pose, f"synthetic frame {i}")
        self.intrinsics = np.repeat(self.K[None], num_frames, 0)
        self.names = [f"{i:05d}" for i in range(num_frames)]
        self.root = Path(f"<synthetic seed={seed}>")
        self.has_depth = True
        self._cache: dict[int, Frame] = {}

    def __len__(self) -> int:
        return len(self.cam_to_world)

    def rescaled(self, s: float):
        """This sequence in a world scaled by s (`jaxmvd.data.sequence.RescaledSequence`)."""
        return RescaledSequence(self, s)

    def __getitem__(self, index: int) -> Frame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} outside a sequence of {len(self)} frames")
        index %= len(self)
        if index not in self._cache:
            image, depth = self.scene.render(self.cam_to_world[index], self.K, self.size)
            self._cache[index] = Frame(image, depth, self.cam_to_world[index].copy(),
                                       self.K.copy(), self.names[index], self.K.copy())
        return self._cache[index]

    def write_dvmvs(self, folder) -> Path:
        """Write the sequence in the DeepVideoMVS layout (PNG images, mm depth, K, poses)."""
        import cv2

        folder = Path(folder)
        (folder / "images").mkdir(parents=True, exist_ok=True)
        (folder / "depth").mkdir(exist_ok=True)
        for i in range(len(self)):
            frame = self[i]
            cv2.imwrite(str(folder / "images" / f"{frame.name}.png"), frame.image[:, :, ::-1])
            depth_mm = np.round(frame.depth * 1000).astype(np.uint16)
            cv2.imwrite(str(folder / "depth" / f"{frame.name}.png"), depth_mm)
        np.savetxt(folder / "K.txt", self.K)
        np.savetxt(folder / "poses.txt", self.cam_to_world.reshape(len(self), 16))
        return folder

    def write_demon(self, folder, views=(0, 1), depth_dtype=np.float16) -> Path:
        """Write frames `views` as a DeMoN / DPSNet pair folder: 0000.jpg, 0001.jpg, ..., depth
        0000.npy, ... (metres, `depth_dtype`, 0 invalid), cam.txt (K) and poses.txt (one
        world-to-camera 3x4 row of 12 numbers per view)."""
        import cv2

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        rows = []
        for j, i in enumerate(views):
            frame = self[i]
            cv2.imwrite(str(folder / f"{j:04d}.jpg"), frame.image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
            np.save(folder / f"{j:04d}.npy", frame.depth.astype(depth_dtype))
            rows.append(np.linalg.inv(frame.cam_to_world)[:3].ravel())
        np.savetxt(folder / "cam.txt", self.K)
        np.savetxt(folder / "poses.txt", np.asarray(rows))
        return folder

    def _depth_mm(self, frame: Frame) -> np.ndarray:
        return np.round(frame.depth * 1000).astype(np.uint16)

    def write_7scenes(self, folder, intrinsics: bool = True) -> Path:
        """Write the 7-Scenes layout (frame-N.color.png, .depth.png in mm, .pose.txt, and
        camera-intrinsics.txt unless `intrinsics` is False)."""
        import cv2

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for i in range(len(self)):
            frame, stem = self[i], folder / f"frame-{i:06d}"
            cv2.imwrite(f"{stem}.color.png", frame.image[:, :, ::-1])
            cv2.imwrite(f"{stem}.depth.png", self._depth_mm(frame))
            np.savetxt(f"{stem}.pose.txt", frame.cam_to_world)
        if intrinsics:
            np.savetxt(folder / "camera-intrinsics.txt", self.K)
        return folder

    def write_scannet(self, folder, depth_suffix: str = ".png") -> Path:
        """Write the ScanNet export layout (color/N.jpg, depth/N.png or .pgm, pose/N.txt,
        intrinsic/intrinsic_color.txt and intrinsic_depth.txt as 4x4)."""
        import cv2

        folder = Path(folder)
        for sub in ("color", "depth", "pose", "intrinsic"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        for i in range(len(self)):
            frame = self[i]
            cv2.imwrite(str(folder / "color" / f"{i}.jpg"), frame.image[:, :, ::-1],
                        [cv2.IMWRITE_JPEG_QUALITY, 95])
            cv2.imwrite(str(folder / "depth" / f"{i}{depth_suffix}"), self._depth_mm(frame))
            np.savetxt(folder / "pose" / f"{i}.txt", frame.cam_to_world)
        K4 = np.eye(4)
        K4[:3, :3] = self.K
        for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
            np.savetxt(folder / "intrinsic" / name, K4)
        return folder


def write_dataset(root, scenes: int, frames: int, size=(240, 320), seed: int = 0, progress: bool = True,
                  step: float = 0.04, textures: tuple[np.ndarray, ...] = ()) -> dict[str, list[str]]:
    """A procedural dataset of `scenes` rooms (`frames` frames each, rendered at `size`) in the
    ScanNet export layout, ROOT/sceneNNNN_00/{color,depth,pose,intrinsic}, with
    ROOT/splits/{train,val,test}.txt (80/10/10 %, at least one scene each from 3 scenes on).
    Scene i is `SyntheticSequence(seed=seed * 100_003 + i, textures=textures)`: the same
    arguments write the same files. Scenes already written (a `.done` marker) are kept: an
    interrupted call continues.
    Returns {split: scene names}."""
    from tqdm import tqdm

    from jaxmvd.data.dataset import write_split_lists

    if scenes < 1 or frames < 2:
        raise ValueError(f"need at least 1 scene and 2 frames, got {scenes} and {frames}")
    root = Path(root)
    names = [f"scene{i:04d}_00" for i in range(scenes)]
    for i, name in enumerate(tqdm(names, desc=f"synth {root}", disable=not progress, unit="scene")):
        folder = root / name
        if (folder / ".done").is_file():
            continue
        scene = SyntheticSequence(frames, size, seed * 100_003 + i, step=step, textures=textures)
        scene.write_scannet(folder)
        (folder / ".done").write_text("")
    return write_split_lists(root, names)
