"""Images from committed task results: exact, canonical-order merge of per-pixel sums.

A result value (what a worker commits for one task) packs the task's pixel ids and its accumulators:
    pixels (n,) int64, sums.<field> (SampleSums), and for pilot tasks pilot.<field> (PilotSums).
Results are merged in task order (pilot tasks p0, p1, ... then final tasks f0, f1, ...), never in
arrival order: Chan's merge of floating-point sums is not associative, and this order is what makes
a farm render bit-identical to the same tasks merged locally.
"""
from __future__ import annotations

import logging
import uuid
from dataclasses import dataclass
from typing import Iterable

import numpy as np
import redis

from renderer.accum import PilotSums, SampleSums
from renderer.sparse_pilot import compact_rows
from service import keys
from service.codec import CodecError, dataclass_arrays, dataclass_from_arrays, pack_arrays, unpack_arrays

log = logging.getLogger(__name__)

_STAGE_RANK = {"p": 0, "f": 1}


def task_key(task_id: str) -> tuple[int, int]:
    """Merge order of a task id: ("p", 3) -> (0, 3); ids like "p3", "f12"."""
    return _STAGE_RANK[task_id[0]], int(task_id[1:])


def pack_result(pixels: np.ndarray, sums: SampleSums, pilot: PilotSums | None) -> bytes:
    """The committed value of one task."""
    arrays = {"pixels": np.asarray(pixels, np.int64), **dataclass_arrays(sums, "sums")}
    if pilot is not None:
        arrays.update(dataclass_arrays(pilot, "pilot"))
    return pack_arrays(arrays)


# SampleSums fields a result committed by an older worker may lack, with what stands in for them:
# no odd-index samples, so its samples count in the even half (still independent of the odd one;
# renderer.reallocate.measured_relmse), and a job whose workers are upgraded mid-way completes
_LATER_SAMPLE_FIELDS = {"odd_sum_rgb": 3, "odd_sum2_rgb": 3, "odd_count": 0}


def unpack_result(data: bytes, n_pixels: int) -> tuple[np.ndarray, SampleSums, PilotSums | None]:
    """Inverse of pack_result, checking every array against the task's pixel count."""
    a = unpack_arrays(data)
    if "sums.count" in a:
        n = a["sums.count"].shape[0]
        for name, width in _LATER_SAMPLE_FIELDS.items():
            if f"sums.{name}" not in a:
                a[f"sums.{name}"] = np.zeros((n, width) if width else n, np.float64 if width else np.int64)
    pixels = a.get("pixels")
    sums = dataclass_from_arrays(SampleSums, a, "sums")
    pilot = dataclass_from_arrays(PilotSums, a, "pilot")
    if pixels is None or sums is None or pixels.ndim != 1:
        raise CodecError("result without pixels or sums")
    n = pixels.shape[0]
    if n and (pixels.min() < 0 or pixels.max() >= n_pixels):
        raise CodecError("result pixel ids out of range")
    parts = list(dataclass_arrays(sums, "s").values())
    if pilot is not None:
        parts += list(dataclass_arrays(pilot, "p").values())
    if any(x.shape[:1] != (n,) for x in parts):
        raise CodecError("result arrays do not match its pixels")
    return pixels, sums, pilot


# A job's results are fetched this many at a time as a merge goes through them: a 4096^2 job's
# 16 384 results, all read at once, were ~2-4 GB of bytes beside the merged arrays in the worker
# and the API (a bad-input sweep, session 26). 32 tiles of 1024 pixels are ~5 MB
RESULTS_BATCH = 32


class Results:
    """A job's committed results as (task id, value) pairs in canonical order (task_key), their
    values fetched RESULTS_BATCH at a time while it is iterated, so that a merge holds a batch of
    values, not all of them. `ids`: the ids, read when it was made; a value deleted since (the
    job's retention, a pilot's results dropped once scheduled) is skipped."""

    canonical = True  # merge_results takes it as it is, not sorted again

    def __init__(self, r: redis.Redis, key: str, ids: list[str]):
        self.r, self.key = r, key
        self.ids = sorted(ids, key=task_key)

    def __len__(self) -> int:
        return len(self.ids)

    def __iter__(self):
        for i in range(0, len(self.ids), RESULTS_BATCH):
            batch = self.ids[i:i + RESULTS_BATCH]
            for tid, value in zip(batch, self.r.hmget(self.key, batch)):
                if value is not None:
                    yield tid, value

    def __eq__(self, other) -> bool:  # a list of the same pairs (tests, callers that compare)
        return list(self) == list(other)


def read_results(r: redis.Redis, job_id: str, stage: str | None = None, since: int = 0) -> Results:
    """Every committed (task id, result value) of the job; with `stage` ("p" or "f"), only the
    results of the tasks whose ids start with it, numbered `since` or more (a tolerance job's image
    does not read its pilot's results, ~260 MB at 1024^2 for a plain pilot with its ray-tree sums,
    nor the final ones the stored merge already holds; nor does its verification task, whose plan
    holds the pilot's values). The values are fetched as they are iterated (Results)."""
    ids = [k.decode() for k in r.hkeys(keys.job_results(job_id))]
    if stage is not None:
        ids = [k for k in ids if k.startswith(stage) and int(k[1:]) >= since]
    return Results(r, keys.job_results(job_id), ids)


@dataclass
class Merged:
    """Whole-image accumulators (pixel id order): final-image sums, the pilot's own sums and tree."""

    sums: SampleSums  # the image's estimate: final tasks, and pilot tasks if include_pilot
    pilot: SampleSums  # pilot tasks only (the scheduling stage's input)
    tree: PilotSums | None  # pilot ray-tree statistics, None if no pilot task carried them
    tasks: int  # results merged (decoded)


def merge_results(results: Iterable[tuple[str, bytes]], n_pixels: int,
                  include_pilot: bool = True, *, image: bool = True, pilot: bool = True,
                  tree: bool = True, pilot_rows: np.ndarray | None = None,
                  into: SampleSums | None = None) -> Merged:
    """Merge (task id, result value) pairs in canonical task order.

    include_pilot: whether the pilot's samples count in the image. True for uniform jobs (their N
    does not depend on the pilot); False for tolerance jobs, whose N does, so pilot samples would
    bias the image (renderer/job.py: the pilot is for statistics only).
    image / pilot: which parts to merge (the other is empty, zero rows: at 1024^2 allocating and
    zeroing the unused part's 143 MB took the scheduling task ~0.4 s): the scheduling stage needs
    only the pilot's sums and tree, an image only its sums. A result no wanted part uses is not
    even decoded: a tolerance job's image skips its pilot results (3/4 of the bytes, 2/3 of the
    merge's CPU on bench/farm_scaling.py's job). tree: whether the pilot part includes its ray-tree
    sums (only planning reads them; the verification round with a stored plan needs the pilot's
    camera-sample sums alone). pilot_rows: the pixels (ascending) the pilot part's rows hold, if
    not every pixel: the sparse round's compact sums (renderer.sparse_pilot.is_compact), each
    pilot result's pixels among them. into: image sums of the results before these to go on
    merging into (updated in place; the same bytes as merging them all from zeros)."""
    m = Merged(into if into is not None else SampleSums.zeros(n_pixels if image else 0),
               SampleSums.zeros((n_pixels if pilot_rows is None else pilot_rows.size) if pilot else 0), None, 0)
    ordered = results if getattr(results, "canonical", False) else sorted(results, key=lambda kv: task_key(kv[0]))
    for tid, data in ordered:
        is_pilot = tid.startswith("p")
        into_image = image and (include_pilot or not is_pilot)
        into_pilot = pilot and is_pilot
        if not (into_image or into_pilot):
            continue
        pixels, sums, ptree = unpack_result(data, n_pixels)
        if into_image:
            m.sums.merge_into(pixels, sums)
        if into_pilot:
            at = pixels if pilot_rows is None else compact_rows(pilot_rows, pixels)
            m.pilot.merge_into(at, sums)
            if tree and ptree is not None:
                if m.tree is None:
                    m.tree = PilotSums.zeros(m.pilot.count.size, ptree.levels)
                m.tree.merge_into(at, ptree)
        m.tasks += 1
    return m


def image(sums: SampleSums, width: int, height: int) -> np.ndarray:
    """(height, width, 3) float64 pixel means, row 0 = top; 0 where nothing was rendered yet."""
    return sums.image().reshape(height, width, 3)


def stderr_map(sums: SampleSums, width: int, height: int) -> np.ndarray:
    """(height, width) measured standard error of each pixel's scalar mean (0 with < 2 samples)."""
    c = np.maximum(sums.count, 1)
    return np.sqrt(sums.variance() / c).reshape(height, width)


# The merged image sums kept under service.keys.job_image, which the outputs start from: a finished
# job's whole merge (the API's, on its first download), or a tolerance job's first final round
# (the verification task's, which merged it anyway), so the outputs merge only the top-up's
# results after it. The fields are what the outputs read (the image sum_rgb and count, the maps
# count and rays, the error maps and the summary m2 and count) and mean, which merging more
# results needs (Chan's merge): 56 of the 136 bytes a pixel. At 1024^2 packing and storing all
# 136 took 0.2-1.2 s of the first download, and the first round's results are ~60% of the ~240 MB
# a finished Cornell job at relMSE 0.01 has.
MERGED_FIELDS = ("sum_rgb", "count", "rays", "m2", "mean")


def pack_merged(sums: SampleSums, through: int) -> bytes:
    """sums (the MERGED_FIELDS) of a job's results merged in task order; through: for a tolerance
    job, how many final results f0 .. f<through - 1> they hold (its image has no pilot results)."""
    return pack_arrays({"through": np.array([through], np.int64),
                        **{f"sums.{k}": getattr(sums, k) for k in MERGED_FIELDS}})


def merged_part(sums: SampleSums) -> SampleSums:
    """sums' MERGED_FIELDS (the same arrays), the other fields zeros that are never written (no
    memory): what write_merged stores of it and read_merged gives back."""
    part = SampleSums.zeros(sums.count.size)
    for name in MERGED_FIELDS:
        setattr(part, name, getattr(sums, name))
    return part


def write_merged(r: redis.Redis, key: str, sums: SampleSums, through: int, ex: int) -> bool:
    """Store pack_merged(sums, through) under the hash `key` in pieces (keys.job_image), replacing
    what was there, expiring after ex seconds. Written to a fresh key and renamed over `key`, so a
    reader sees the old merge or the new one whole, never pieces of both. False (and a warning in
    the log, nothing half-written left but an expiring stray) if Redis refuses it, e.g. at its
    maxmemory: the merge is a cache; without it the outputs merge the results again."""
    blob = pack_merged(sums, through)
    step = keys.MERGED_PIECE_BYTES
    view = memoryview(blob)  # pieces that are views, not copies of the blob: 896 MB at 4096^2
    pieces = [view[i:i + step] for i in range(0, len(blob), step)]
    version = uuid.uuid4().hex
    tmp = f"{key}:writing:{version}"
    pipe = r.pipeline(transaction=False)
    pipe.hset(tmp, mapping={"pieces": len(pieces), "version": version})
    pipe.expire(tmp, ex)  # first: a stray left by a failure below expires
    for i, piece in enumerate(pieces):
        pipe.hset(tmp, str(i), piece)
    try:
        # every piece must have been taken before the rename: at maxmemory one HSET fails and the
        # next, smaller one may not
        failed = [x for x in pipe.execute(raise_on_error=False) if isinstance(x, Exception)]
        if failed:
            raise failed[0]
        r.rename(tmp, key)
    except redis.RedisError as exc:
        log.warning("the merged image sums (%d bytes) were not stored under %s: %s", len(blob), key, exc)
        try:
            r.delete(tmp)
        except redis.RedisError:
            pass  # it expires
        return False
    return True


def read_merged(r: redis.Redis, key: str, n_pixels: int) -> tuple[SampleSums, int] | None:
    """(sums of n_pixels, through) that write_merged stored under `key`; None if there are none, or
    they are incomplete or not what write_merged writes (unpack_merged), or were replaced while
    being read (the version, which every write draws anew, read before and after the pieces)."""
    try:
        count, version = r.hmget(key, ["pieces", "version"])
        # one piece a reply: a connection keeps a reply buffer the size of its largest reply
        parts = [r.hget(key, str(i)) for i in range(int(count))] if count is not None else []
        still = r.hget(key, "version") if parts else None
    except (redis.ResponseError, ValueError):  # WRONGTYPE: a value some other code wrote there
        return None
    if count is None or not parts or any(p is None for p in parts) or still != version:
        return None
    return unpack_merged(b"".join(parts), n_pixels)


def unpack_merged(blob: bytes, n_pixels: int) -> tuple[SampleSums, int] | None:
    """(sums of n_pixels, through) from pack_merged's bytes, the fields it lacks zeros (never read);
    None if the bytes do not hold them all."""
    try:
        arrays = unpack_arrays(blob)
    except CodecError:
        return None
    sums = SampleSums.zeros(n_pixels)
    through = arrays.get("through")
    if through is None or through.shape != (1,) or through.dtype != np.int64 or through[0] < 0:
        return None
    for name in MERGED_FIELDS:
        got, want = arrays.get(f"sums.{name}"), getattr(sums, name)
        if got is None or got.shape != want.shape or got.dtype != want.dtype:
            return None
        setattr(sums, name, got)
    return sums, int(through[0])
