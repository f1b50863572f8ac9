"""Datasets of many scenes: a root with one folder per scene, and split lists.

    dataset:ROOT[:SPLIT[:STRIDE]]     e.g. "dataset:/data/scannet:train", "dataset:/data/synth:val:5",
                                      "dataset:/data/synth::5" (every scene, every 5th frame)

A scene is a folder in any layout `open_sequence` reads (detected per scene). Scenes are the
folders of ROOT, or of ROOT/scans and ROOT/scans_test in ScanNet's own tree. A split is a list
of scene names, one a line: ROOT/splits/SPLIT.txt, ScanNet's ROOT/scannetv2_SPLIT.txt, ROOT/SPLIT.txt
or DeMoN's ROOT/test_SPLIT.txt (`--split sun3d` reads test_sun3d.txt), or a list file's path; no
split, or no list for it, means every scene. Each scene becomes one `FrameRange` over all its
frames (every STRIDE-th a keyframe), so datasets and `SEQ:START:STOP` ranges mix in one list.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

from jaxmvd.data.keyframes import FrameRange, parse_ranges

PREFIX = "dataset:"


@dataclass(frozen=True)
class DatasetSpec:
    root: Path
    split: str | None = None
    stride: int = 1


def parse_dataset(spec: str) -> DatasetSpec:
    """DatasetSpec of "dataset:ROOT[:SPLIT[:STRIDE]]"."""
    if not spec.startswith(PREFIX):
        raise ValueError(f"{spec!r} is not dataset:ROOT[:SPLIT[:STRIDE]]")
    parts = spec[len(PREFIX):].split(":")
    stride = 1
    if len(parts) >= 3 and parts[-1].isdigit():
        stride = int(parts.pop())
    # "ROOT::4": no split; a split may be a list file's path ("ROOT:lists/held_out.txt")
    split = parts.pop() or None if len(parts) >= 2 and ("/" not in parts[-1] or parts[-1].endswith(".txt")) \
        else None
    root = ":".join(parts)
    if not root:
        raise ValueError(f"{spec!r}: no dataset root")
    if stride < 1:
        raise ValueError(f"{spec!r}: stride must be >= 1")
    return DatasetSpec(Path(root).expanduser(), split, stride)


def split_list(root: Path, split: str) -> Path | None:
    """The file listing the scenes of `split`, or None. `split` may also be the path of a list
    file of its own (e.g. a held-out list kept beside the code, for a dataset that ships none)."""
    if split.endswith(".txt") and Path(split).expanduser().is_file():
        return Path(split).expanduser()
    for path in (root / "splits" / f"{split}.txt", root / f"scannetv2_{split}.txt", root / f"{split}.txt",
                 root / f"test_{split}.txt"):  # (DeMoN's test lists: test_sun3d.txt, test_mvs.txt, ...)
        if path.is_file():
            return path
    return None


def _holds_caches(folder: Path) -> bool:
    """A folder of prepared caches (`jaxmvd prepare ROOT --out ROOT/cache`) is not a scene."""
    return any((child / "manifest.json").is_file() for child in folder.iterdir() if child.is_dir())


def _scene_folders(root: Path) -> dict[str, Path]:
    """{scene name: folder}: ROOT/scans and ROOT/scans_test (ScanNet's tree), else ROOT's folders."""
    tops = [root / d for d in ("scans", "scans_test") if (root / d).is_dir()] or [root]
    out = {}
    for top in tops:
        for folder in sorted(p for p in top.iterdir() if p.is_dir()):
            if folder.name == "splits" or folder.name.startswith(".") or _holds_caches(folder):
                continue
            out.setdefault(folder.name, folder)
    return out


def list_scenes(root, split: str | None = None) -> list[Path]:
    """The scene folders of a dataset root in `split` (None: all), in the list's order."""
    root = Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root {root} does not exist")
    folders = _scene_folders(root)
    if split is None:
        scenes = list(folders.values())
    else:
        listing = split_list(root, split)
        if listing is None:
            warnings.warn(f"{root}: no list for split {split!r} (splits/{split}.txt, scannetv2_{split}.txt, "
                          f"{split}.txt or test_{split}.txt): using every scene", stacklevel=2)
            scenes = list(folders.values())
        else:
            names = [line.strip() for line in listing.read_text().splitlines() if line.strip()]
            missing = [n for n in names if n not in folders]
            if missing:
                warnings.warn(f"{listing}: {len(missing)} listed scene(s) have no folder under {root} "
                              f"(e.g. {missing[:3]}): left out", stacklevel=2)
            scenes = [folders[n] for n in names if n in folders]
    if not scenes:
        raise ValueError(f"dataset {root} split {split!r} has no scene")
    return scenes


def dataset_ranges(spec: str) -> tuple[FrameRange, ...]:
    """One FrameRange per scene of a "dataset:..." spec."""
    d = parse_dataset(spec)
    return tuple(FrameRange(str(folder), 0, -1, d.stride) for folder in list_scenes(d.root, d.split))


def write_split_lists(root, names: list[str], fractions=(0.8, 0.1, 0.1)) -> dict[str, list[str]]:
    """Write ROOT/splits/{train,val,test}.txt from scene names (in order, by `fractions`; at
    least one scene each for val and test when there are 3 or more)."""
    n = len(names)
    n_val = max(1, round(fractions[1] * n)) if n >= 3 else 0
    n_test = max(1, round(fractions[2] * n)) if n >= 3 else 0
    n_train = n - n_val - n_test
    splits = {"train": names[:n_train], "val": names[n_train:n_train + n_val],
              "test": names[n_train + n_val:]}
    (Path(root) / "splits").mkdir(parents=True, exist_ok=True)
    for split, members in splits.items():
        (Path(root) / "splits" / f"{split}.txt").write_text("".join(f"{m}\n" for m in members))
    return splits


def parse_sources(spec: str) -> tuple[FrameRange, ...]:
    """Frame ranges of a config's data list: "SEQ:START:STOP[:STRIDE]" items (`parse_ranges`)
    and "dataset:ROOT[:SPLIT[:STRIDE]]" items (one range per scene), comma-separated, mixed."""
    out = []
    for item in filter(None, (x.strip() for x in spec.split(","))):
        out.extend(dataset_ranges(item) if item.startswith(PREFIX) else parse_ranges(item))
    return tuple(out)
