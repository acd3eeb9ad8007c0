"""Sequence replay across episodes and parallel envs, persisted on disk as it fills.

Data model
----------
Every env index feeds its own *stream*: the steps of that env in the order they were taken,
across episode boundaries (``is_first`` marks the first step of each episode). A stream is
cut into *chunks* of ``chunk_size`` steps. Each Replay session (one process lifetime) opens
fresh streams, so a stream never spans a crash or a resume; the previous session's streams
stay in the replay as closed streams.

Sampling
--------
``sample(B, T)`` returns ``B`` windows of ``T`` consecutive steps, each taken from one stream
(so it may span chunk boundaries, never stream boundaries), as arrays shaped ``(B, T, ...)``.
Windows are drawn uniformly over all valid start positions of all streams:

* ``respect_episodes=False`` (default, as in DreamerV3): every start with ``T`` steps after it
  in its stream is valid, so a window may cross into the next episode. The agent must then
  reset its latent state wherever ``is_first`` is True inside the window.
* ``respect_episodes=True``: a window is valid only if ``is_first`` is False at positions
  ``1 .. T-1``; position 0 may be an episode start or any step inside an episode (then the
  agent starts from its initial latent state mid-episode). Episodes shorter than ``T``
  yield no windows in this mode.

Recency weighting (``recency = r > 0``): a window whose first step has global insertion
time ``t`` is drawn with probability proportional to ``exp(-r * (t_new - t) / span)``, where
``t_new`` is the newest step's time and ``span = t_new - t_oldest + 1`` over the steps held,
i.e. the oldest data is ``e**r`` times less likely than the newest (r=0: uniform). Insertion
time counts ``add()`` calls over all envs and sessions; seeded data is older than all own data.

Persistence and durability
--------------------------
With a ``directory``, each stream is written as ``<stream>-<index>.npz`` chunk files
(written to a temp file, then renamed, so a chunk file is always complete). The chunk being
filled is also logged step by step in an append-only write-ahead log ``<stream>-<index>.wal``:
a JSON header describing a fixed record layout, then one record per step (the raw bytes of
every key, the insertion time, a CRC32). On ``load`` a log is replayed up to its first torn
or corrupt record and turned into a chunk file.

* ``durable=True`` (default): each record is written to the OS (one unbuffered ``write``)
  before ``add()`` returns. The OS page cache survives the death of the Python process
  (``kill -9``, an exception, Ctrl-C), so such a crash loses at most the step in flight.
  It does not survive a power loss or kernel crash (the kernel writes back within ~30 s).
* ``fsync=True`` additionally calls ``os.fsync`` on every step, so a power loss or kernel
  crash also loses at most the step in flight: use it on the real bench (tens of steps/s).
* ``durable=False``: records are buffered (1 MiB) and reach the OS on ``flush()``,
  ``close()`` and whenever a chunk is full; a crash loses up to the buffered steps.

Measured (``benchmarks/replay_speed.py``, 64x64x3 images, 4 envs, 2 shared CPU cores):
in memory ~13 us/step; persisted ~48 us (buffered) vs ~54 us (durable) per step, i.e. the
per-step write costs only ~6 us: most of the cost is writing every byte twice (log + chunk
file) at page-cache speed; fsync ~3.4 ms/step. ``sample(16, 64)`` ~1.9 ms (copy-bound).

Capacity and eviction
---------------------
At most ``capacity`` steps are held; when exceeded, whole chunks are evicted, oldest first
(their files are deleted). The chunk being filled by a live env is never evicted.

One process at a time may write to a directory; ``seed_from`` only reads the other one.
"""

from __future__ import annotations

import bisect
import contextlib
import json
import os
import struct
import threading
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Replay", "ReplayError"]

_WAL_MAGIC = b"MDRWAL01"
_TIME_KEY = "_t"  # per-step insertion time, stored beside the data keys in chunk files
_REQUIRED = ("is_first",)


class ReplayError(ValueError):
    """Malformed step, mismatched replay data or unreadable replay file."""


@dataclass(frozen=True)
class _Field:
    name: str
    dtype: np.dtype
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return int(self.dtype.itemsize * np.prod(self.shape, dtype=np.int64))

    def to_json(self) -> list:
        return [self.name, self.dtype.str, list(self.shape)]

    @classmethod
    def from_json(cls, item: list) -> _Field:
        return cls(item[0], np.dtype(item[1]), tuple(item[2]))


class _Chunk:
    """Consecutive steps of one stream; arrays may be longer than ``length`` while filling."""

    __slots__ = ("index", "data", "t", "length")

    def __init__(self, index: int, data: dict[str, np.ndarray], t: np.ndarray, length: int):
        self.index = index
        self.data = data
        self.t = t
        self.length = length


class _Starts:
    """Growable sorted int64 array of valid window starts with a cheap drop-from-front."""

    def __init__(self, upto: int):
        self.buf = np.empty(256, np.int64)
        self.lo = 0
        self.hi = 0
        self.upto = upto  # next start position not yet examined

    def __len__(self) -> int:
        return self.hi - self.lo

    def extend(self, new: np.ndarray) -> None:
        n = len(new)
        if self.hi + n > len(self.buf):
            live = self.buf[self.lo : self.hi]
            size = max(len(self.buf), 2 * (len(live) + n))
            buf = np.empty(size, np.int64) if size > len(self.buf) else self.buf
            buf[: len(live)] = live  # overlapping copy is fine: numpy buffers it
            self.buf, self.lo, self.hi = buf, 0, len(live)
        self.buf[self.hi : self.hi + n] = new
        self.hi += n

    def drop_below(self, head: int) -> None:
        if self.hi > self.lo and self.buf[self.lo] < head:
            self.lo += int(np.searchsorted(self.buf[self.lo : self.hi], head))


class _Stream:
    """One env's steps in order: chunks at absolute positions ``starts``, ``[head, end)``."""

    def __init__(self, name: str, prefix: str, live: bool):
        self.name = name  # unique key in the replay
        self.prefix = prefix  # file name prefix of its chunk files
        self.live = live
        self.chunks: list[_Chunk] = []
        self.starts: list[int] = []
        self.end = 0
        self.open: _Chunk | None = None  # chunk being filled (live streams only)
        self.wal: _Wal | None = None
        self.valid: dict[tuple[int, bool], _Starts] = {}

    @property
    def head(self) -> int:
        return self.starts[0] if self.starts else self.end

    def append_chunk(self, chunk: _Chunk) -> None:
        self.chunks.append(chunk)
        self.starts.append(self.end)
        self.end += chunk.length

    def locate(self, pos: int) -> int:
        """Index into ``chunks`` of the chunk holding absolute position ``pos``."""
        return bisect.bisect_right(self.starts, pos) - 1

    def gather(self, key: str, a: int, b: int) -> np.ndarray:
        """Values of ``key`` at absolute positions ``[a, b)``."""
        parts = []
        k = self.locate(a)
        pos = a
        while pos < b:
            chunk, start = self.chunks[k], self.starts[k]
            n = min(b - pos, chunk.length - (pos - start))
            parts.append(chunk.data[key][pos - start : pos - start + n])
            pos += n
            k += 1
        return np.concatenate(parts) if len(parts) > 1 else parts[0]


class _Wal:
    """Append-only per-step log of one chunk: header, then fixed-size records with CRC32."""

    def __init__(self, path: Path, fields: list[_Field], meta: dict, durable: bool, fsync: bool):
        self.path = path
        self.fsync = fsync
        self.file = open(path, "xb", buffering=0 if durable else 1 << 20)  # noqa: SIM115
        header = json.dumps({**meta, "fields": [f.to_json() for f in fields]}).encode()
        self._write(_WAL_MAGIC + struct.pack("<I", len(header)) + header)
        # One reusable record buffer with a typed view per field: no per-step allocation.
        size = sum(f.nbytes for f in fields) + 8
        self.record = np.zeros(size + 4, np.uint8)
        self.views = []
        offset = 0
        for f in fields:
            raw = self.record[offset : offset + f.nbytes]
            self.views.append(raw.view(f.dtype).reshape(f.shape))
            offset += f.nbytes
        self.time_view = self.record[offset : offset + 8].view("<i8")
        self.payload = self.record[:size]
        self.crc_view = self.record[size:].view("<u4")

    def _write(self, data: Any) -> None:
        view = memoryview(data).cast("B")
        while view:  # an unbuffered write may be partial
            view = view[self.file.write(view) :]
        if self.fsync:
            self.file.flush()
            os.fsync(self.file.fileno())

    def append(self, rows: list[np.ndarray], t: int) -> None:
        for view, row in zip(self.views, rows, strict=True):
            view[...] = row
        self.time_view[0] = t
        self.crc_view[0] = zlib.crc32(self.payload)
        self._write(self.record)

    def flush(self, fsync: bool = False) -> None:
        self.file.flush()
        if fsync:
            os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()


def _read_wal(path: Path) -> tuple[list[_Field], dict[str, np.ndarray], np.ndarray] | None:
    """Records of a write-ahead log up to the first torn or corrupt one; None if no header."""
    raw = path.read_bytes()
    head = len(_WAL_MAGIC) + 4
    if len(raw) < head or not raw.startswith(_WAL_MAGIC):
        return None
    (hlen,) = struct.unpack("<I", raw[len(_WAL_MAGIC) : head])
    try:
        header = json.loads(raw[head : head + hlen])
        fields = [_Field.from_json(item) for item in header["fields"]]
    except (ValueError, KeyError, TypeError):
        return None  # the header itself was torn: the log holds no steps
    size = sum(f.nbytes for f in fields) + 8
    n = (len(raw) - head - hlen) // (size + 4)  # a truncated last record is ignored
    recs = np.frombuffer(raw, np.uint8, count=n * (size + 4), offset=head + hlen)
    recs = recs.reshape(n, size + 4)
    crcs = recs[:, size:].copy().view("<u4")[:, 0]
    good = 0
    while good < n and zlib.crc32(recs[good, :size]) == crcs[good]:
        good += 1  # stop at the first corrupt record (e.g. garbage after a power loss)
    recs = recs[:good]
    data, offset = {}, 0
    for f in fields:
        data[f.name] = recs[:, offset : offset + f.nbytes].copy().view(f.dtype)
        data[f.name] = data[f.name].reshape((good, *f.shape))
        offset += f.nbytes
    t = recs[:, offset : offset + 8].copy().view("<i8")[:, 0].astype(np.int64)
    return fields, data, t


def _parse_name(path: Path) -> tuple[str, int] | None:
    stream, _, index = path.stem.rpartition("-")
    return (stream, int(index)) if stream and index.isdigit() else None


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray], fsync: bool) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_dir(directory: Path, repair: bool) -> list[tuple[str, list[_Chunk], list[_Field]]]:
    """Streams stored in ``directory`` as (file prefix, chunks in order, fields).

    With ``repair`` (own directory), logs are turned into chunk files and stale temp files
    removed; without (seeding from another run's directory) nothing there is changed.
    """
    files: dict[tuple[str, int], tuple[list[_Field], dict[str, np.ndarray], np.ndarray]] = {}
    npz = {p for p in directory.glob("*.npz") if _parse_name(p)}
    for path in sorted(directory.glob("*.wal")):
        key = _parse_name(path)
        if key is None:
            continue
        if path.with_suffix(".npz") in npz:
            if repair:  # crashed after the chunk file was renamed into place
                path.unlink()
            continue
        rec = _read_wal(path)
        if rec is not None and len(rec[2]):
            files[key] = rec
            if repair:
                _atomic_savez(path.with_suffix(".npz"), {**rec[1], _TIME_KEY: rec[2]}, True)
        if repair:
            path.unlink()
    if repair:
        for tmp in directory.glob(".*.tmp"):
            tmp.unlink()
    for path in npz:
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:  # zipfile/OSError/ValueError: all mean an unreadable chunk
            raise ReplayError(
                f"replay chunk {path} is unreadable ({type(e).__name__}: {e}); "
                "move it out of the replay directory to continue without it"
            ) from e
        if _TIME_KEY not in arrays:
            raise ReplayError(f"replay chunk {path} has no {_TIME_KEY!r} array: not a replay chunk")
        t = arrays.pop(_TIME_KEY)
        fields = [_Field(k, v.dtype, v.shape[1:]) for k, v in arrays.items()]
        files[_parse_name(path)] = (fields, arrays, t)

    streams: list[tuple[str, list[_Chunk], list[_Field]]] = []
    for stream, index in sorted(files):
        fields, data, t = files[(stream, index)]
        prev = streams[-1] if streams else None
        # A gap in chunk indices (a chunk file removed by hand) starts a new stream.
        if prev is None or prev[0] != stream or prev[1][-1].index != index - 1:
            streams.append((stream, [], fields))
        streams[-1][1].append(_Chunk(index, data, t, len(t)))
    return streams


class Replay:
    """Sequence replay over parallel env streams, persisted in chunks with a write-ahead log.

    Args:
        directory: where chunks are written; existing data there is loaded (resume).
            None keeps everything in memory only.
        capacity: maximum number of steps held; oldest whole chunks are evicted beyond it.
        chunk_size: steps per chunk file.
        batch_length: default window length ``T`` for ``sample``.
        recency: recency weighting exponent ``r`` (0 = uniform); see the module docstring.
        seed: seed of the sampling RNG.
        respect_episodes: default for ``sample``: only windows not crossing an episode start.
        durable: write each step to the OS before ``add`` returns (survives ``kill -9``).
        fsync: also fsync each step (survives power loss; ~1 ms per step).

    Steps are dicts of arrays: the observation keys plus ``action``, ``reward``,
    ``is_first``, ``is_terminal`` (only ``is_first`` is required). The first step added (or
    the data loaded) fixes the keys, shapes and dtypes; float64 is stored as float32. Later
    steps must match (values are cast within the same kind, e.g. a Python float reward).
    Thread-safe: one actor thread may ``add`` while a learner thread ``sample``s.
    """

    def __init__(
        self,
        directory: str | Path | None,
        capacity: int = 1_000_000,
        chunk_size: int = 1024,
        batch_length: int = 64,
        recency: float = 0.0,
        seed: int = 0,
        respect_episodes: bool = False,
        durable: bool = True,
        fsync: bool = False,
    ):
        if chunk_size < 1 or batch_length < 1:
            raise ValueError(
                f"chunk_size and batch_length must be >= 1, got {chunk_size}, {batch_length}"
            )
        if capacity < chunk_size:
            raise ValueError(f"capacity ({capacity}) must be at least chunk_size ({chunk_size})")
        if recency < 0:
            raise ValueError(f"recency must be >= 0, got {recency}")
        self.directory = Path(directory) if directory is not None else None
        self.capacity = capacity
        self.chunk_size = chunk_size
        self.batch_length = batch_length
        self.recency = recency
        self.respect_episodes = respect_episodes
        self.durable = durable
        self.fsync = fsync
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._fields: list[_Field] | None = None
        self._names: frozenset[str] = frozenset()
        self._streams: dict[str, _Stream] = {}
        self._live: dict[int, _Stream] = {}
        self._len = 0
        self._num_added = 0
        self._closed = False
        # Session id: sortable by creation time, unique across processes.
        self._session = f"{time.time_ns():016x}{os.urandom(2).hex()}"
        self._lockfile = None
        if self.directory is not None:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._lockfile = _lock_directory(self.directory)
            for name, chunks, fields in _read_dir(self.directory, repair=True):
                self._insert_stream(name, chunks, fields, source=self.directory)
            times = [int(c.t.max()) for s in self._streams.values() for c in s.chunks]
            self._num_added = max([t + 1 for t in times if t >= 0], default=0)
            self._evict()

    @classmethod
    def load(cls, directory: str | Path, **kwargs: Any) -> Replay:
        """Resume the replay persisted in ``directory`` (every chunk and log there is read)."""
        if not Path(directory).is_dir():
            raise FileNotFoundError(f"no replay directory at {directory}")
        return cls(directory, **kwargs)

    # ----------------------------------------------------------------------------- adding

    def add(self, step: Mapping[str, Any], env_index: int = 0) -> None:
        """Append one step of env ``env_index``; on return it is in memory and logged."""
        with self._lock:
            if self._closed:
                raise RuntimeError("Replay.add after close()")
            if self._fields is None:
                self._set_fields(_infer_fields(step))
            rows = self._check(step)
            stream = self._live.get(env_index)
            if stream is None:
                if not isinstance(env_index, int | np.integer) or env_index < 0:
                    raise ValueError(f"env_index must be an int >= 0, got {env_index!r}")
                env_index = int(env_index)
                name = f"{self._session}-e{env_index:03d}"
                stream = self._live[env_index] = _Stream(name, name, live=True)
                self._streams[stream.name] = stream
            if stream.open is None:
                self._open_chunk(stream)
            chunk = stream.open
            t = self._num_added
            if stream.wal is not None:  # log first: a step is added once it is logged
                stream.wal.append(rows, t)
            i = chunk.length
            for f, row in zip(self._fields, rows, strict=True):
                chunk.data[f.name][i] = row
            chunk.t[i] = t
            chunk.length += 1
            stream.end += 1
            self._len += 1
            self._num_added += 1
            if chunk.length == self.chunk_size:
                self._close_chunk(stream)
            if self._len > self.capacity:
                self._evict()

    def add_batch(self, steps: Mapping[str, Any]) -> None:
        """Append one step of each env; the leading dim of every value is the env index."""
        sizes = {k: len(v) for k, v in steps.items()}
        if len(set(sizes.values())) > 1:
            raise ReplayError(f"add_batch: leading dims (number of envs) differ: {sizes}")
        n = next(iter(sizes.values()), 0)
        for e in range(n):
            self.add({k: v[e] for k, v in steps.items()}, env_index=e)

    def _set_fields(self, fields: list[_Field]) -> None:
        missing = [k for k in _REQUIRED if k not in {f.name for f in fields}]
        if missing:
            raise ReplayError(
                f"step has no {missing} key(s); keys given: {[f.name for f in fields]}"
            )
        self._fields = fields
        self._names = frozenset(f.name for f in fields)

    def _check(self, step: Mapping[str, Any]) -> list[np.ndarray]:
        if step.keys() != self._names:
            missing = sorted(self._names - step.keys())
            extra = sorted(step.keys() - self._names)
            raise ReplayError(
                f"step keys differ from the replay's: missing {missing}, unexpected {extra} "
                f"(keys fixed by the first step or the loaded data: {sorted(self._names)})"
            )
        rows = []
        for f in self._fields:
            v = step[f.name]
            a = v if type(v) is np.ndarray else np.asarray(v)
            if a.shape != f.shape:
                raise ReplayError(f"step[{f.name!r}] has shape {a.shape}, expected {f.shape}")
            if a.dtype != f.dtype and not np.can_cast(a.dtype, f.dtype, "same_kind"):
                raise ReplayError(f"step[{f.name!r}] has dtype {a.dtype}, expected {f.dtype}")
            rows.append(a)
        return rows

    def _open_chunk(self, stream: _Stream) -> None:
        index = stream.chunks[-1].index + 1 if stream.chunks else 0
        n = self.chunk_size
        data = {f.name: np.empty((n, *f.shape), f.dtype) for f in self._fields}
        chunk = _Chunk(index, data, np.empty(n, np.int64), 0)
        stream.open = chunk
        stream.append_chunk(chunk)
        if self.directory is not None:
            path = self.directory / f"{stream.prefix}-{index:06d}.wal"
            meta = {"stream": stream.prefix, "index": index}
            stream.wal = _Wal(path, self._fields, meta, self.durable, self.fsync)

    def _write_chunk(self, stream: _Stream, chunk: _Chunk) -> None:
        n = chunk.length
        arrays = {k: v[:n] for k, v in chunk.data.items()}
        arrays[_TIME_KEY] = chunk.t[:n]
        path = self.directory / f"{stream.prefix}-{chunk.index:06d}.npz"
        _atomic_savez(path, arrays, self.fsync)

    def _close_chunk(self, stream: _Stream) -> None:
        """Persist the open chunk as a chunk file, then drop its log (order matters)."""
        chunk, stream.open = stream.open, None
        if stream.wal is not None:
            self._write_chunk(stream, chunk)
            stream.wal.close()
            stream.wal.path.unlink()
            stream.wal = None

    # --------------------------------------------------------------------------- eviction

    def _evict(self) -> None:
        while self._len > self.capacity:
            oldest = None
            for s in self._streams.values():
                evictable = s.chunks and s.chunks[0] is not s.open
                if evictable and (oldest is None or s.chunks[0].t[0] < oldest.chunks[0].t[0]):
                    oldest = s
            if oldest is None:
                return  # only chunks being filled are left
            chunk = oldest.chunks.pop(0)
            oldest.starts.pop(0)
            self._len -= chunk.length
            if self.directory is not None:
                path = self.directory / f"{oldest.prefix}-{chunk.index:06d}.npz"
                path.unlink(missing_ok=True)
            if not oldest.chunks and not oldest.live:
                del self._streams[oldest.name]

    # --------------------------------------------------------------------------- sampling

    def sample(
        self, batch_size: int, length: int | None = None, respect_episodes: bool | None = None
    ) -> dict[str, np.ndarray]:
        """``batch_size`` windows of ``length`` consecutive steps of one stream each.

        Returns a dict of arrays shaped ``(batch_size, length, ...)``, one per step key.
        Raises ReplayError if no stream holds a valid window yet.
        """
        T = self.batch_length if length is None else length
        respect = self.respect_episodes if respect_episodes is None else respect_episodes
        if T < 1 or batch_size < 1:
            raise ValueError(f"batch_size and length must be >= 1, got {batch_size}, {T}")
        with self._lock:
            streams = list(self._streams.values())
            valids = [self._update_valid(s, T, respect) for s in streams]
            counts = np.array([len(v) for v in valids], np.int64)
            total = int(counts.sum())
            if total == 0:
                longest = max((s.end - s.head for s in streams), default=0)
                hint = " without an episode start inside" if respect else ""
                raise ReplayError(
                    f"cannot sample windows of {T} steps{hint}: no env stream holds one yet "
                    f"(longest stream: {longest} steps); add more steps or sample shorter windows"
                )
            cum = np.cumsum(counts)
            if self.recency > 0:
                t_new = self._num_added - 1
                t_old = min(int(s.chunks[0].t[0]) for s in streams if s.chunks)
                scale = self.recency / (t_new - t_old + 1)
            plan: list[tuple[_Stream, int, int]] = []
            while len(plan) < batch_size:
                m = batch_size - len(plan) if self.recency == 0 else 4 * batch_size
                u = self._rng.integers(0, total, size=m)
                which = np.searchsorted(cum, u, side="right")
                local = u - (cum[which] - counts[which])
                accept = self._rng.random(m)
                for w, i, a in zip(which.tolist(), local.tolist(), accept.tolist(), strict=True):
                    s, v = streams[w], valids[w]
                    pos = int(v.buf[v.lo + i])
                    k = s.locate(pos)
                    if self.recency > 0:
                        t = s.chunks[k].t[pos - s.starts[k]]
                        if a >= np.exp(-scale * (t_new - t)):
                            continue  # rejection sampling: accepted with prob. weight/max
                    plan.append((s, pos, k))
                    if len(plan) == batch_size:
                        break
            # Snapshot the chunk pieces under the lock; the data they point at is immutable.
            pieces = []
            for s, pos, k in plan:
                parts, filled = [], 0
                while filled < T:
                    chunk, start = s.chunks[k], s.starts[k]
                    off = pos + filled - start
                    n = min(T - filled, chunk.length - off)
                    parts.append((chunk, off, n, filled))
                    filled += n
                    k += 1
                pieces.append(parts)
            fields = self._fields
        out = {f.name: np.empty((batch_size, T, *f.shape), f.dtype) for f in fields}
        for b, parts in enumerate(pieces):
            for chunk, off, n, filled in parts:
                for name, arr in out.items():
                    arr[b, filled : filled + n] = chunk.data[name][off : off + n]
        return out

    def _update_valid(self, s: _Stream, T: int, respect: bool) -> _Starts:
        """Valid window starts of stream ``s``, extended by the steps added since last time."""
        v = s.valid.get((T, respect))
        if v is None:
            v = s.valid[(T, respect)] = _Starts(s.head)
        head = s.head
        v.drop_below(head)
        v.upto = max(v.upto, head)
        last = s.end - T  # last start with T steps after it
        if last >= v.upto:
            new = np.arange(v.upto, last + 1, dtype=np.int64)
            if respect:
                firsts = s.gather("is_first", int(v.upto), s.end)
                cs = np.concatenate([[0], np.cumsum(firsts, dtype=np.int64)])
                j = new - v.upto
                new = new[cs[j + T] - cs[j + 1] == 0]  # no is_first at positions 1..T-1
            v.extend(new)
            v.upto = last + 1
        return v

    # ---------------------------------------------------------------------- seeding, misc

    def seed_from(self, other: str | Path) -> int:
        """Add the steps persisted in another replay directory (read only) as older data.

        Used to pre-train in simulation and fine-tune elsewhere: the other run's streams
        become closed streams here (copied into this replay's directory when it has one),
        with insertion times before all of this replay's own steps, so recency weighting
        and eviction treat them as the oldest data. Streams already present are skipped,
        so seeding twice is harmless. Returns the number of steps added.
        """
        other = Path(other)
        if not other.is_dir():
            raise FileNotFoundError(f"no replay directory at {other}")
        with self._lock:
            have = {s.prefix for s in self._streams.values()}
            streams = [s for s in _read_dir(other, repair=False) if s[0] not in have]
            if not streams:
                return 0
            t_max = max(int(c.t.max()) for _, chunks, _ in streams for c in chunks)
            t_min = min(
                [int(s.chunks[0].t[0]) for s in self._streams.values() if s.chunks], default=0
            )
            shift = min(t_min, 0) - t_max - 1
            added = 0
            for name, chunks, fields in streams:
                for c in chunks:
                    c.t = c.t + shift
                stream = self._insert_stream(name, chunks, fields, source=other)
                if self.directory is not None:
                    for c in chunks:
                        self._write_chunk(stream, c)
                added += stream.end
            self._evict()
            return added

    def _insert_stream(
        self, prefix: str, chunks: list[_Chunk], fields: list[_Field], source: Path
    ) -> _Stream:
        if self._fields is None:
            self._set_fields(fields)
        mine = {f.name: f for f in self._fields}
        theirs = {f.name: f for f in fields}
        if mine.keys() != theirs.keys():
            raise ReplayError(
                f"replay stream {prefix} in {source} has keys {sorted(theirs)}, "
                f"expected {sorted(mine)}"
            )
        for k, f in theirs.items():
            if (f.shape, f.dtype) != (mine[k].shape, mine[k].dtype):
                raise ReplayError(
                    f"replay stream {prefix} in {source}: key {k!r} is {f.dtype}{list(f.shape)}, "
                    f"expected {mine[k].dtype}{list(mine[k].shape)}"
                )
        name = prefix if prefix not in self._streams else f"{prefix}@{chunks[0].index}"
        stream = _Stream(name, prefix, live=False)
        for c in chunks:
            stream.append_chunk(c)
            self._len += c.length
        self._streams[name] = stream
        return stream

    def __len__(self) -> int:
        return self._len

    def holds_window(self, length: int | None = None) -> bool:
        """True once some env stream holds a window of ``length`` steps (default
        ``batch_length``) that ``sample`` can draw. The steps of all streams together can
        reach ``length`` long before that (8 envs of 2 steps are 16 steps, no 16-step
        window)."""
        T = self.batch_length if length is None else length
        with self._lock:
            return any(len(self._update_valid(s, T, self.respect_episodes))
                       for s in self._streams.values())

    @property
    def num_steps_added(self) -> int:
        """Steps added by ``add`` over this replay's life (resumed sessions included)."""
        return self._num_added

    def stats(self) -> dict[str, int]:
        """Counts for progress displays and logs."""
        with self._lock:
            return {
                "steps": self._len,
                "steps_added": self._num_added,
                "streams": len(self._streams),
                "chunks": sum(len(s.chunks) for s in self._streams.values()),
            }

    def flush(self) -> None:
        """Push buffered log writes to the OS and fsync them (survive power loss from here)."""
        with self._lock:
            for s in self._live.values():
                if s.wal is not None:
                    s.wal.flush(fsync=True)

    def close(self) -> None:
        """Write partly filled chunks as chunk files, drop their logs; ends this session."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for s in self._live.values():
                if s.open is not None:
                    self._close_chunk(s)
                s.live = False
            self._live.clear()
            if self._lockfile is not None:
                self._lockfile.close()  # releases the directory lock

    def __enter__(self) -> Replay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _lock_directory(directory: Path) -> Any:
    """Hold an exclusive lock on ``directory`` while this process writes to it.

    flock locks die with the process (also on kill -9), so a crashed run never blocks a resume.
    """
    f = open(directory / ".lock", "a+")  # noqa: SIM115 (held open for the replay's life)
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locking, one writer is up to the user
        return f
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        owner = f.read().strip() or "?"
        f.close()
        raise ReplayError(
            f"replay directory {directory} is in use by another Replay (pid {owner}); "
            "close it first, or seed from the directory with seed_from() instead"
        ) from None
    with contextlib.suppress(OSError):
        f.truncate(0)
        f.write(str(os.getpid()))
        f.flush()
    return f


def _infer_fields(step: Mapping[str, Any]) -> list[_Field]:
    fields = []
    for name, v in step.items():
        if not isinstance(name, str) or not name or name.startswith("_"):
            raise ReplayError(
                f"step key {name!r} is invalid: use a non-empty string not starting with '_'"
            )
        a = np.asarray(v)
        if a.dtype.kind not in "biuf":
            raise ReplayError(
                f"step[{name!r}] has dtype {a.dtype}; only bool, int, uint and "
                "float arrays can be stored"
            )
        dtype = np.dtype(np.float32) if a.dtype == np.float64 else a.dtype
        fields.append(_Field(name, dtype, a.shape))
    return fields
