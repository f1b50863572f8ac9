"""A prepared training cache: triangulated keyframes of many scenes in array_record shards.

    jaxmvd prepare dataset:/data/scannet:train --out /data/cache      # or prepare(...) below

CACHE/KEY/ holds one shard per scene (`shards/NNNNN.array_record`, one serialised example per
record), `index.P.jsonl` (one line per finished scene: its frame range, shard, examples,
keyframes and views, calibration; P the writing process), `skipped.P.jsonl` (scenes that failed
to open, with the reason) and `manifest.json` (every setting the examples depend on). KEY is a
hash of the manifest, so a changed setting writes a new cache beside the old one, never into it.
A killed prepare continues from its last finished scene; several processes split the scenes
(scene i goes to process i mod count). Examples keep the training arrays' exact values (images
as the uint8 they were resized to).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from jaxmvd.data.keyframes import FrameRange
from jaxmvd.geometry.triangulation import MIN_VIEW_HESSIAN
from jaxmvd.pipeline.keyframe import RELATIVE_DEPTH_RANGE

CACHE_VERSION = 1
# The arrays of one example, as the DRN's training batches name them (`jaxmvd.train.data`).
EXAMPLE_KEYS = ("image", "gt_depth", "K", "tri_depth", "confidence", "normals", "keyframe", "views", "range")


def _weights_hash(variables) -> str | None:
    """A short hash of a network's weights (the examples depend on RAFT's and the normal net's)."""
    if variables is None:
        return None
    import jax

    digest = hashlib.sha1()
    for leaf in jax.tree_util.tree_leaves(variables):
        digest.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return digest.hexdigest()[:16]


def manifest_of(ranges, d, raft=None, normal_network=None) -> dict:
    """Everything the examples of `ranges` depend on (`d`: the run's DataSettings)."""
    return {
        "version": CACHE_VERSION,
        "ranges": [{"sequence": str(Path(r.sequence).resolve()) if Path(r.sequence).is_dir() else r.sequence,
                    "start": r.start, "stop": r.stop, "stride": r.stride} for r in ranges],
        "size": list(d.size), "policy": d.policy, "num_views": d.num_views,
        "offsets": [list(o) for o in (d.train_offsets or (d.offsets,))],
        "flow": d.flow, "normals": d.normals,
        "raft": ({"variant": raft.model.variant,
                  "iters": raft.iters, "weights": _weights_hash(raft.variables)}
                 if d.flow.startswith("raft") and raft is not None else None),
        "normal_weights": _weights_hash(normal_network[1]) if normal_network is not None else None,
        "min_view_hessian": MIN_VIEW_HESSIAN,
        # Written only for the scale-free gate, so that the metric runs' caches keep their keys.
        **({"depth_gate": {"relative": list(RELATIVE_DEPTH_RANGE)}} if d.scale_free else {}),
    }


def cache_key(manifest: dict) -> str:
    return hashlib.sha1(json.dumps(manifest, sort_keys=True).encode()).hexdigest()[:16]


def serialise(example: dict) -> bytes:
    from flax.serialization import msgpack_serialize

    return msgpack_serialize({k: np.asarray(example[k]) for k in EXAMPLE_KEYS})


def deserialise(record: bytes) -> dict[str, np.ndarray]:
    """One example, with the image back in [0, 1] float32 as training uses it."""
    from flax.serialization import msgpack_restore

    x = msgpack_restore(record)
    x["image"] = x["image"].astype(np.float32) / 255.0
    return x


@dataclass
class PrepareSummary:
    directory: str
    scenes: int
    prepared_now: int
    keyframes: int
    skipped: int
    bytes: int
    seconds: float

    def __str__(self) -> str:
        per = self.seconds / max(self.keyframes, 1)
        return (f"{self.directory}: {self.scenes} scene(s) ({self.prepared_now} prepared now, {self.skipped} "
                f"skipped), {self.keyframes} keyframes, {self.bytes / 2**20:.1f} MiB "
                f"({self.bytes / max(self.keyframes, 1) / 2**10:.0f} KiB per keyframe); "
                f"{self.seconds:.1f} s, {per:.2f} s per keyframe prepared now")


def _read_jsonl(paths) -> list[dict]:
    out = []
    for path in paths:
        for line in Path(path).read_text().splitlines():
            if line.strip():
                out.append(json.loads(line))
    return out


def _append_line(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _file_sha1(path: Path) -> str:
    digest = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _damage(directory: Path, entry: dict) -> str | None:
    """Why an index entry's shard cannot be trusted (missing, another size or content than when
    it was written), or None. Entries of older caches carry no size or hash: their records are read."""
    shard = directory / "shards" / entry["shard"]
    if not shard.is_file():
        return "missing"
    if "sha1" not in entry:
        from array_record.python.array_record_module import ArrayRecordReader

        try:
            reader = ArrayRecordReader(str(shard))
            records = reader.read_all()
            reader.close()
            for record in records:
                deserialise(record)
        except Exception as err:  # noqa: BLE001 (Riegeli and the deserialiser raise many kinds)
            return f"unreadable ({type(err).__name__}: {err})"
        count = entry["examples"]
        return None if len(records) == count else f"{len(records)} records, not {count}"
    size = shard.stat().st_size
    if size != entry["bytes"]:
        return f"{size} bytes, written as {entry['bytes']}"
    if _file_sha1(shard) != entry["sha1"]:
        return "its bytes changed since it was written"
    return None


def _drop_damaged(directory: Path, process_index: int, process_count: int) -> list[str]:
    """Check this process's share of the shards; the damaged ones are deleted and their index
    lines dropped (rewritten atomically), so that they are prepared again. Returns 'shard: why'."""
    damaged = []
    for index_file in sorted(directory.glob("index.*.jsonl")):
        entries = _read_jsonl([index_file])
        keep = []
        for entry in entries:
            why = _damage(directory, entry) if entry["range"] % process_count == process_index else None
            if why is None:
                keep.append(entry)
                continue
            damaged.append(f"{directory / 'shards' / entry['shard']}: {why}")
            (directory / "shards" / entry["shard"]).unlink(missing_ok=True)
        if len(keep) != len(entries):
            tmp = index_file.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text("".join(json.dumps(e) + "\n" for e in keep))
            os.replace(tmp, index_file)
    return damaged


def _scene_examples(index: int, frames: FrameRange, d, raft, normal_network) -> tuple[list[dict], dict]:
    """(examples, index entry) of one scene, over every offset set of the settings."""
    from jaxmvd.data.catalog import open_named
    from jaxmvd.train.data import _calibration, triangulated_keyframes

    examples = []
    for offsets in d.train_offsets or (d.offsets,):
        part = triangulated_keyframes(frames, size=d.size, policy=d.policy, offsets=offsets,
                                      num_views=d.num_views, flow=d.flow, normals=d.normals, cache_dir=None,
                                      raft=raft, normal_network=normal_network, progress=False,
                                      scale_free=d.scale_free)
        for i in range(len(part["image"])):
            ex = {k: part[k][i] for k in part}
            ex["image"] = np.round(ex["image"] * 255.0).astype(np.uint8)  # resized uint8 images: exact
            ex["range"] = np.int32(index)
            examples.append(ex)
    seq, _ = open_named(frames.sequence)
    entry = {"range": index, "sequence": frames.sequence, "keyframes": [int(e["keyframe"]) for e in examples],
             "views": [np.asarray(e["views"]).tolist() for e in examples], "calibration": _calibration(seq),
             "format": seq.format}
    return examples, entry


def prepare(ranges, d, out, *, raft=None, normal_network=None, strict: bool = False, progress: bool = True,
            process_index: int = 0, process_count: int = 1, kill_after: int = -1) -> PrepareSummary:
    """Write (or complete) the prepared cache of `ranges` under OUT/KEY (see the module); returns
    its summary. Scenes that fail to open or triangulate are reported and skipped (`strict`:
    the first one raises). `kill_after` (tests): exit abruptly after that many scenes, as if killed."""
    from array_record.python.array_record_module import ArrayRecordWriter
    from tqdm import tqdm

    ranges = list(ranges)
    manifest = manifest_of(ranges, d, raft, normal_network)
    directory = Path(out) / cache_key(manifest)
    (directory / "shards").mkdir(parents=True, exist_ok=True)
    manifest_file = directory / "manifest.json"
    if not manifest_file.is_file():
        tmp = manifest_file.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
        os.replace(tmp, manifest_file)
    index_file = directory / f"index.{process_index}.jsonl"
    skipped_file = directory / f"skipped.{process_index}.jsonl"
    damaged = _drop_damaged(directory, process_index, process_count)
    if damaged:
        warnings.warn(f"{len(damaged)} damaged shard(s) deleted, to be prepared again: "
                      + "; ".join(damaged[:5]) + (" ..." if len(damaged) > 5 else ""), stacklevel=2)
    done = {e["range"] for e in _read_jsonl(directory.glob("index.*.jsonl"))}
    done |= {e["range"] for e in _read_jsonl(directory.glob("skipped.*.jsonl"))}
    mine = [i for i in range(len(ranges)) if i % process_count == process_index and i not in done]
    t0, keyframes_now, scenes_now = time.perf_counter(), 0, 0
    bar = tqdm(mine, desc=f"prepare {directory.name}", disable=not progress, unit="scene")
    for i in bar:
        frames = ranges[i]
        try:
            examples, entry = _scene_examples(i, frames, d, raft, normal_network)
        except (OSError, ValueError) as err:  # a scene that cannot be read or has no keyframe
            if strict:
                raise ValueError(f"scene {frames.sequence}: {err}") from err
            warnings.warn(f"scene {frames.sequence} skipped: {err}", stacklevel=2)
            _append_line(skipped_file, {"range": i, "sequence": frames.sequence, "reason": str(err)})
            continue
        shard = directory / "shards" / f"{i:05d}.array_record"
        tmp = shard.with_name(f"{shard.name}.{os.getpid()}.tmp")
        writer = ArrayRecordWriter(str(tmp), "group_size:1")  # group 1: fast random access
        for ex in examples:
            writer.write(serialise(ex))
        writer.close()
        os.replace(tmp, shard)  # the shard is complete before the index names it
        _append_line(index_file, {**entry, "shard": shard.name, "examples": len(examples),
                                  "bytes": shard.stat().st_size, "sha1": _file_sha1(shard)})
        keyframes_now, scenes_now = keyframes_now + len(examples), scenes_now + 1
        bar.set_postfix(keyframes=keyframes_now)
        if scenes_now == kill_after:
            os._exit(3)  # as if killed: no cleanup
    cache = PreparedCache(directory)
    skipped = _read_jsonl(directory.glob("skipped.*.jsonl"))
    if skipped:
        reasons = "; ".join(f"{s['sequence']}: {s['reason']}" for s in skipped[:5])
        print(f"{len(skipped)} scene(s) skipped: {reasons}" + (" ..." if len(skipped) > 5 else ""))
    return PrepareSummary(str(directory), len(cache.entries), len(mine), len(cache), len(skipped),
                          sum(p.stat().st_size for p in cache.shards), time.perf_counter() - t0)


class PreparedCache:
    """Random access to a prepared cache's examples: len(cache), cache[i] -> dict of arrays,
    `source()` the grain data source over its shards (records in index order)."""

    def __init__(self, directory):
        self.directory = Path(directory)
        if not (self.directory / "manifest.json").is_file():
            raise FileNotFoundError(f"{self.directory} is not a prepared cache (no manifest.json)")
        self.manifest = json.loads((self.directory / "manifest.json").read_text())
        self.entries = sorted(_read_jsonl(self.directory.glob("index.*.jsonl")), key=lambda e: e["range"])
        self.shards = [self.directory / "shards" / e["shard"] for e in self.entries]
        self._source = None

    def complete(self) -> bool:
        """Every range of the manifest is prepared or skipped."""
        skipped = {e["range"] for e in _read_jsonl(self.directory.glob("skipped.*.jsonl"))}
        return {e["range"] for e in self.entries} | skipped == set(range(len(self.manifest["ranges"])))

    def source(self):
        import grain.python as grain

        if self._source is None:
            if not self.shards:
                raise ValueError(f"{self.directory}: the cache holds no example")
            self._source = grain.ArrayRecordDataSource([str(p) for p in self.shards])
        return self._source

    def __len__(self) -> int:
        return sum(e["examples"] for e in self.entries)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        try:
            return deserialise(self.source()[i])
        except Exception as err:  # noqa: BLE001 (Riegeli's errors name no file: name the shard)
            if not 0 <= i < len(self):
                raise
            # The shards are opened together, so the failing one need not hold record i: check each.
            damaged = [f"{self.directory / 'shards' / e['shard']} ({why})" for e in self.entries
                       if (why := _damage(self.directory, e)) is not None]
            ends = np.cumsum([e["examples"] for e in self.entries])
            n = int(np.searchsorted(ends, i, side="right"))
            where = ", ".join(damaged) or str(self.shards[n])
            raise ValueError(f"{self.directory}: example {i} cannot be read ({type(err).__name__}: {err}); "
                             f"damaged shard(s): {where}. Run the same `jaxmvd prepare` (or training) again: "
                             "it checks every shard and writes the damaged ones again") from err

    def summary(self) -> dict:
        return {"directory": str(self.directory), "scenes": len(self.entries), "keyframes": len(self),
                "bytes": sum(p.stat().st_size for p in self.shards), **{"settings": self.manifest}}


def summary_dict(summary: PrepareSummary) -> dict:
    return asdict(summary)


def prepared_cache(ranges, d, root, *, raft=None, normal_network=None, progress: bool = True,
                   strict: bool = False) -> PreparedCache:
    """The complete prepared cache of `ranges` under ROOT, preparing what is missing first. In a
    multi-process run each process prepares its share of the scenes and all meet; on hosts that
    share no filesystem each then prepares the rest itself."""
    import jax

    index, count = jax.process_index(), jax.process_count()
    summary = prepare(ranges, d, root, raft=raft, normal_network=normal_network, strict=strict,
                      progress=progress and index == 0, process_index=index, process_count=count)
    if count > 1:  # every share written before anyone reads (a coordination-service barrier)
        from orbax.checkpoint import multihost

        multihost.get_barrier_sync_fn()(key=f"jaxmvd_prepare_{Path(summary.directory).name}",
                                        timeout_ms=6 * 3600 * 1000)
    cache = PreparedCache(summary.directory)
    if not cache.complete():
        prepare(ranges, d, root, raft=raft, normal_network=normal_network, strict=strict, progress=False)
        cache = PreparedCache(summary.directory)
    if index == 0 and summary.prepared_now:
        print(summary)
    return cache
