"""ScenarioStore: a converted dataset on disk, opened lazily, read by memory-mapped slices.

Layout of a store folder:
  store.json          format name and version (marks the folder as a store)
  manifest.json       the complete shards, their byte sizes and scenario ids (replaced atomically)
  shard-NNNNN.mpps    a shard: 64-byte-aligned raw (or zlib) array blobs, then a JSON footer, then a trailer
  writer.lock         present while a writer holds the store (an flock, released by the kernel if it dies)

A shard is written to a temporary name, fsynced and renamed, and only then listed in the
manifest, so a killed writer leaves every listed shard whole; a re-run adopts any finished shard
the manifest missed, deletes temporaries, and skips scenario ids already stored. One writer at a
time: a second one gets StoreLockedError naming the holder's pid.

Integrity (format version 2): the footer gives each array blob's crc32, the trailer the footer's
crc32 and its own; every read checks the blobs of the scenario it returns and that the shard's
scenario ids are the ones the manifest lists, so a flipped byte or a manifest describing another
writer's shard is a StoreError naming the shard, scenario and array. crc32 catches corruption,
not deliberate forgery. Version-1 stores (no checksums) still open and read unchecked.
Format chosen by `benchmarks/store.py`: raw memory-mapped blobs read a WOMD-sized scenario in
0.25 ms unchecked (median), against 0.30 ms for Arrow IPC record batches and 3.0 ms for npz
files; the crc32 checks every read makes bring it to 0.47 ms. The zlib codec trades 3.2 ms reads
for a smaller store (used for the embedded dataset).
"""

from __future__ import annotations

import fcntl
import json
import mmap
import os
import re
import struct
import time
import weakref
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.data.scenario import ARRAY_FIELDS, SCALAR_FIELDS, Scenario, ScenarioError

FORMAT_NAME = "mpp-scenario-store"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # version 1: no checksums
SHARD_MAGIC = b"MPPSHRD1"
_END = {1: b"MPPEND01", 2: b"MPPEND02"}
_TRAILER = {
    1: struct.Struct("<QQ8s"),  # footer offset, footer length, end magic
    2: struct.Struct("<QQII8s"),  # footer offset, footer length, footer crc32, crc32 of the 20 bytes before, end magic
}
_ALIGN = 64
SHARD_NAME = re.compile(r"shard-(\d{5,})\.mpps")
LOCK_FILE = "writer.lock"
DAMAGED_SUFFIX = ".damaged"
DEFAULT_DATASET_DIR = Path(__file__).resolve().parent / "default"


class StoreError(RuntimeError):
    """A store that cannot be opened or read; the message names the path."""


class StoreLockedError(StoreError):
    """Another live process is writing the store (`pid` is the holder's, None when unknown)."""

    def __init__(self, path: Path, pid: int | None):
        self.path = path
        self.pid = pid
        holder = f"pid {pid}" if pid is not None else "a process whose pid is not yet recorded"
        super().__init__(
            f"{path}: another writer ({holder}) holds this store (lock {path / LOCK_FILE}); "
            "wait for it to finish or write into another folder"
        )


class StoreCorruptError(StoreError):
    """Bytes on disk that fail their checksum or contradict the manifest."""


def resolve_store_path(path_or_name: str | os.PathLike[str]) -> Path:
    """A store folder from a path or a dataset name (`default` = the embedded synthetic set)."""
    if str(path_or_name) == "default":
        return DEFAULT_DATASET_DIR
    return Path(path_or_name)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk or a kill mid-write leaves no half-written temporary behind
        tmp.unlink(missing_ok=True)
        raise


def _atomic_write_json(path: Path, obj: Any) -> None:
    _atomic_write_bytes(path, json.dumps(obj, indent=None, separators=(",", ":")).encode())


def _read_store_json(root: Path) -> dict[str, Any]:
    meta_path = root / "store.json"
    if not root.is_dir():
        raise StoreError(f"{root}: no such store folder")
    if not meta_path.is_file():
        raise StoreError(f"{root}: not a ScenarioStore (no store.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(f"{meta_path}: unreadable store.json ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        got = meta.get("format") if isinstance(meta, dict) else meta
        raise StoreError(f"{meta_path}: format {got!r} is not {FORMAT_NAME!r}")
    if meta.get("version") not in READABLE_VERSIONS:
        raise StoreError(
            f"{meta_path}: store version {meta.get('version')!r}, this mpp-env reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    return meta


def _shard_number(name: str) -> int | None:
    match = SHARD_NAME.fullmatch(name)
    return int(match.group(1)) if match else None


def _read_manifest(root: Path) -> list[dict[str, Any]]:
    """The manifest's shard entries, each checked: a shard file name inside the store, its ids and size."""
    path = root / "manifest.json"
    if not path.is_file():
        raise StoreError(
            f"{path}: missing (the list of the store's shards); "
            f"rebuild it from the shards with `mpp data repair {root}`"
        )
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(f"{path}: unreadable manifest ({e}); rebuild it with `mpp data repair {root}`") from e
    shards = manifest.get("shards") if isinstance(manifest, dict) else None
    if not isinstance(shards, list):
        raise StoreError(f"{path}: no 'shards' list; rebuild it with `mpp data repair {root}`")
    for k, entry in enumerate(shards):
        name = entry.get("file") if isinstance(entry, dict) else None
        if not isinstance(name, str) or _shard_number(name) is None:
            raise StoreError(
                f"{path}: shard entry {k} names {name!r}, not a shard file inside the store (shard-NNNNN.mpps)"
            )
        ids = entry.get("ids")
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise StoreError(f"{path}: shard entry {k} ({name}) has no list of scenario ids")
        if "bytes" in entry and (not isinstance(entry["bytes"], int) or isinstance(entry["bytes"], bool)):
            raise StoreError(f"{path}: shard entry {k} ({name}) has a non-integer 'bytes' {entry['bytes']!r}")
    return shards


def _write_manifest(root: Path, shards: list[dict[str, Any]], version: int) -> None:
    _atomic_write_json(root / "manifest.json", {"version": version, "shards": shards})


# ---- shard bytes --------------------------------------------------------------------------------
def _read_footer(path: Path, buf: Any, expected_size: int | None = None) -> tuple[dict[str, Any], int]:
    """The shard's footer and the offset where it starts, after checking header, trailer and footer crc."""
    size = len(buf)
    if expected_size is not None and size != expected_size:
        raise StoreCorruptError(f"{path}: shard is {size} bytes, the manifest says {expected_size} (truncated?)")
    if size < len(SHARD_MAGIC) + _TRAILER[1].size or bytes(buf[: len(SHARD_MAGIC)]) != SHARD_MAGIC:
        raise StoreCorruptError(f"{path}: not a shard or truncated (bad header)")
    end = bytes(buf[size - 8 :])
    version = next((v for v, magic in _END.items() if magic == end), None)
    if version is None or size < len(SHARD_MAGIC) + _TRAILER[version].size:
        raise StoreCorruptError(f"{path}: shard truncated or corrupt (bad trailer)")
    trailer = bytes(buf[size - _TRAILER[version].size :])
    if version == 1:
        offset, length, _ = _TRAILER[1].unpack(trailer)
    else:
        offset, length, footer_crc, trailer_crc, _ = _TRAILER[2].unpack(trailer)
        if zlib.crc32(trailer[:20]) != trailer_crc:
            raise StoreCorruptError(f"{path}: shard trailer fails its checksum (corrupt)")
    if offset < len(SHARD_MAGIC) or offset + length + _TRAILER[version].size != size:
        raise StoreCorruptError(f"{path}: shard truncated or corrupt (bad trailer)")
    footer_bytes = bytes(buf[offset : offset + length])
    if version == 2 and zlib.crc32(footer_bytes) != footer_crc:
        raise StoreCorruptError(f"{path}: shard footer fails its checksum (corrupt)")
    try:
        footer = json.loads(footer_bytes)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreCorruptError(f"{path}: shard footer unreadable ({e})") from e
    got = footer.get("version") if isinstance(footer, dict) else None
    if got != version or not isinstance(footer.get("scenarios"), list):
        raise StoreCorruptError(f"{path}: shard footer version {got!r} does not match its trailer (version {version})")
    return footer, offset


def _footer_ids(path: Path, footer: dict[str, Any]) -> list[str]:
    try:
        return [str(e["scalars"]["scenario_id"]) for e in footer["scenarios"]]
    except (KeyError, TypeError) as e:
        raise StoreCorruptError(f"{path}: shard footer has a scenario entry without an id ({e!r})") from e


def encode_shard(scenarios: list[Scenario], codec: str = "raw", level: int = 6, version: int = FORMAT_VERSION) -> bytes:
    """Serialize scenarios into one shard's bytes (version 2: with checksums; 1: the old layout, for old stores)."""
    if codec not in ("raw", "zlib"):
        raise ValueError(f"unknown codec {codec!r}; use 'raw' or 'zlib'")
    if version not in READABLE_VERSIONS:
        raise ValueError(f"unknown shard version {version!r}; known: {READABLE_VERSIONS}")
    parts: list[bytes] = [SHARD_MAGIC]
    pos = len(SHARD_MAGIC)
    entries = []
    for sc in scenarios:
        arrays = {}
        for name, arr in sc.arrays().items():
            pad = (-pos) % _ALIGN
            if pad:
                parts.append(b"\0" * pad)
                pos += pad
            raw = np.ascontiguousarray(arr).tobytes()
            blob = zlib.compress(raw, level) if codec == "zlib" else raw
            parts.append(blob)
            arrays[name] = [pos, len(blob), arr.dtype.str, list(arr.shape), codec]
            if version >= 2:
                arrays[name].append(zlib.crc32(blob))
            pos += len(blob)
        scalars = {f: getattr(sc, f) for f in SCALAR_FIELDS}
        entries.append({"scalars": scalars, "metadata": sc.metadata, "arrays": arrays})
    footer = json.dumps({"version": version, "scenarios": entries}, separators=(",", ":")).encode()
    parts.append(footer)
    if version == 1:
        parts.append(_TRAILER[1].pack(pos, len(footer), _END[1]))
    else:
        head = struct.pack("<QQI", pos, len(footer), zlib.crc32(footer))
        parts.append(head + struct.pack("<I", zlib.crc32(head)) + _END[2])
    return b"".join(parts)


def _ids_mismatch(path: Path, found: list[str], listed: list[str]) -> str:
    k = next((k for k, (a, b) in enumerate(zip(found, listed)) if a != b), min(len(found), len(listed)))
    here = repr(found[k]) if k < len(found) else "nothing"
    there = repr(listed[k]) if k < len(listed) else "nothing"
    return (
        f"{path}: holds {len(found)} scenarios, the manifest lists {len(listed)}; position {k} holds {here} where "
        f"the manifest lists {there} (rewritten by another writer?); rebuild the manifest from the shards with "
        f"`mpp data repair {path.parent}`"
    )


def _duplicates(ids: Iterable[str]) -> list[str]:
    return sorted(i for i, n in Counter(ids).items() if n > 1)


class _Shard:
    """One opened shard: its memory map and footer, checked against the manifest's ids on open."""

    def __init__(self, path: Path, expected_size: int | None = None, expected_ids: list[str] | None = None,
                 store_version: int = FORMAT_VERSION):
        self.path = path
        try:
            self._file = open(path, "rb")
        except OSError as e:
            raise StoreError(f"{path}: cannot open shard ({e})") from e
        try:
            self.buf = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ) if os.path.getsize(path) else b""
            footer, self.footer_offset = _read_footer(path, self.buf, expected_size)
            self.version: int = footer["version"]
            if self.version != store_version:
                raise StoreCorruptError(
                    f"{path}: shard format version {self.version} in a version-{store_version} store"
                    + (" (a shard without checksums)" if self.version < store_version else "")
                )
            self.entries: list[dict[str, Any]] = footer["scenarios"]
            self.ids = _footer_ids(path, footer)
            if expected_ids is not None and self.ids != list(expected_ids):
                raise StoreCorruptError(_ids_mismatch(path, self.ids, list(expected_ids)))
        except BaseException:
            self._file.close()
            raise

    def close(self) -> None:
        # Arrays handed out still reference the map; mmap.close would fail, so drop our references only.
        self._file.close()

    def _array(self, sid: str, name: str, spec: Any, verify: bool) -> np.ndarray:
        where = f"{self.path}: scenario {sid!r} array {name!r}"
        try:
            offset, nbytes, dtype, shape = int(spec[0]), int(spec[1]), np.dtype(spec[2]), tuple(map(int, spec[3]))
            codec = spec[4]
            crc = spec[5] if self.version >= 2 else None
        except (IndexError, TypeError, ValueError) as e:
            raise StoreCorruptError(f"{where}: malformed footer entry {spec!r} ({e})") from e
        if dtype != ARRAY_FIELDS[name][0]:
            raise StoreCorruptError(f"{where}: stored as {dtype}, expected {ARRAY_FIELDS[name][0]}")
        if offset < len(SHARD_MAGIC) or nbytes < 0 or offset + nbytes > self.footer_offset:
            raise StoreCorruptError(f"{where}: blob [{offset}, {offset + nbytes}) lies outside the shard's data")
        blob = memoryview(self.buf)[offset : offset + nbytes]
        if verify and crc is not None and zlib.crc32(blob) != crc:
            raise StoreCorruptError(f"{where}: fails its checksum (crc32 {zlib.crc32(blob):08x}, footer says "
                                    f"{int(crc):08x}); the shard is corrupt")
        count = int(np.prod(shape))
        want = count * dtype.itemsize
        if codec == "raw":
            if nbytes != want:
                raise StoreCorruptError(f"{where}: {nbytes} bytes for shape {list(shape)} ({want} expected)")
            arr = np.frombuffer(self.buf, dtype=dtype, count=count, offset=offset)
        elif codec == "zlib":
            try:
                inflater = zlib.decompressobj()
                data = inflater.decompress(blob, want)
            except zlib.error as e:
                raise StoreCorruptError(f"{where}: zlib blob undecodable ({e})") from e
            if len(data) != want or inflater.unconsumed_tail:
                raise StoreCorruptError(f"{where}: inflates to a size other than shape {list(shape)} ({want} bytes)")
            arr = np.frombuffer(data, dtype=dtype)
        else:
            raise StoreCorruptError(f"{where}: unknown codec {codec!r}")
        return arr.reshape(shape)

    def scenario(self, local: int, verify: bool = True) -> Scenario:
        entry = self.entries[local]
        sid = self.ids[local]
        try:
            kwargs: dict[str, Any] = dict(entry["scalars"])
            arrays = entry["arrays"].items()
            metadata = dict(entry.get("metadata", {}))
        except (KeyError, TypeError, AttributeError, ValueError) as e:
            raise StoreCorruptError(f"{self.path}: scenario {sid!r}: malformed footer entry ({e!r})") from e
        for name, spec in arrays:
            if name in ARRAY_FIELDS:
                kwargs[name] = self._array(sid, name, spec, verify)
        try:
            return Scenario(metadata=metadata, **kwargs)
        except (TypeError, ValueError) as e:
            raise StoreCorruptError(f"{self.path}: scenario {sid!r}: cannot be rebuilt from its footer ({e})") from e

    def padding_problems(self) -> list[str]:
        """Bytes between blobs (alignment padding) that are not zero: corruption no blob checksum covers."""
        try:
            covered = sorted(
                (int(spec[0]), int(spec[0]) + int(spec[1])) for e in self.entries for spec in e["arrays"].values()
            )
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
            return [f"{self.path}: malformed footer array entries ({e!r})"]
        pos, problems = len(SHARD_MAGIC), []
        view = memoryview(self.buf)
        for start, stop in [*covered, (self.footer_offset, self.footer_offset)]:
            if start > pos and any(view[pos:start]):
                problems.append(f"{self.path}: non-zero padding in bytes [{pos}, {start}) (corrupt)")
            pos = max(pos, stop)
        return problems


# ---- reading --------------------------------------------------------------------------------------
class ScenarioStore:
    """Random access to a converted dataset: `len(store)`, `store[i]`, `store.ids`, iteration.

    Opening reads only `store.json` and `manifest.json`; shards are memory-mapped on first access.
    With `verify` (the default) every read checks the crc32 of each array blob it returns.
    """

    def __init__(self, path: str | os.PathLike[str], verify: bool = True):
        self.path = resolve_store_path(path)
        self.meta = _read_store_json(self.path)
        self.version: int = self.meta["version"]
        self.verify = verify
        self._shard_info = _read_manifest(self.path)
        counts = np.array([len(s["ids"]) for s in self._shard_info], np.int64)
        self._ends = np.cumsum(counts)
        self.ids: list[str] = [i for s in self._shard_info for i in s["ids"]]
        self._index: dict[str, int] | None = None
        self._shards: dict[int, _Shard] = {}

    @property
    def checksummed(self) -> bool:
        """Whether the store's shards carry checksums (format version 2 on); version-1 stores read unchecked."""
        return self.version >= 2

    def __len__(self) -> int:
        return len(self.ids)

    def _shard(self, k: int) -> _Shard:
        shard = self._shards.get(k)
        if shard is None:
            info = self._shard_info[k]
            shard = self._shards[k] = _Shard(self.path / info["file"], info.get("bytes"), info["ids"], self.version)
        return shard

    def __getitem__(self, i: int) -> Scenario:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: index {i} out of range for {n} scenarios")
        i = i % n
        k = int(np.searchsorted(self._ends, i, side="right"))
        local = i - (int(self._ends[k - 1]) if k else 0)
        return self._shard(k).scenario(local, self.verify)

    def index_of(self, scenario_id: str) -> int:
        if self._index is None:
            self._index = {sid: i for i, sid in enumerate(self.ids)}
        try:
            return self._index[scenario_id]
        except KeyError:
            raise KeyError(f"{self.path}: no scenario {scenario_id!r}") from None

    def get(self, scenario_id: str) -> Scenario:
        return self[self.index_of(scenario_id)]

    def __iter__(self) -> Iterator[Scenario]:
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        """Close the shard files (memory maps stay valid for arrays already read)."""
        for shard in getattr(self, "_shards", {}).values():  # getattr: __del__ after a failed __init__
            shard.close()
        self._shards = {}

    def __enter__(self) -> ScenarioStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ScenarioStore({str(self.path)!r}, {len(self)} scenarios)"


def _check_shard(shard: _Shard) -> list[str]:
    """Every problem in one opened shard: blob checksums, decoding, `validate()`, padding."""
    problems = []
    for local in range(len(shard.entries)):
        try:
            shard.scenario(local, verify=True).validate()
        except StoreError as e:
            problems.append(str(e))
        except ScenarioError as e:
            problems.append(f"{shard.path}: {e}")
    return problems + shard.padding_problems()


def verify_store(path: str | os.PathLike[str]) -> list[str]:
    """Read and check everything in a store; one line per problem (empty: intact).

    Checks the manifest, every listed shard's size, trailer, footer, ids, array checksums (version 2),
    decoding and `Scenario.validate()`, zero padding, and shard files the manifest does not list.
    """
    store = ScenarioStore(path, verify=True)
    problems: list[str] = []
    try:
        for k in range(len(store._shard_info)):
            try:
                shard = store._shard(k)
            except StoreError as e:
                problems.append(str(e))
                continue
            problems.extend(_check_shard(shard))
    finally:
        store.close()
    listed = {s["file"] for s in store._shard_info}
    for p in sorted(store.path.glob("shard-*.mpps")):
        if p.name not in listed and _shard_number(p.name) is not None:
            problems.append(f"{p}: a shard the manifest does not list (`mpp data repair {store.path}` adopts it)")
    dupes = _duplicates(store.ids)
    if dupes:
        problems.append(f"{store.path / 'manifest.json'}: {len(dupes)} scenario ids listed twice, e.g. {dupes[0]!r}")
    return problems


# ---- writing ----------------------------------------------------------------------------------------
_HELD_LOCKS: weakref.WeakSet[_WriterLock] = weakref.WeakSet()


class _WriterLock:
    """An exclusive flock on STORE/writer.lock holding the owner's pid; the kernel drops it if the owner dies.

    The file is deleted on release (while still locked); an acquirer that locked a file since deleted
    sees another inode at the path and tries again, so two processes never both hold the store.
    """

    def __init__(self, root: Path):
        self.path = root / LOCK_FILE
        self._pid = os.getpid()
        while True:
            try:
                f = open(self.path, "a+")
            except OSError as e:
                raise StoreError(f"{root}: cannot create the writer lock {self.path} ({e})") from e
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = self._holder(f)
                f.close()
                raise StoreLockedError(root, pid) from None
            try:
                same = os.path.samestat(os.stat(self.path), os.fstat(f.fileno()))
            except FileNotFoundError:
                same = False
            if same:
                break
            f.close()
        f.seek(0)
        f.truncate()
        f.write(f"{self._pid}\n")
        f.flush()
        self._file: Any = f
        _HELD_LOCKS.add(self)

    @staticmethod
    def _holder(f: Any) -> int | None:
        for _ in range(20):  # the holder writes its pid just after locking
            f.seek(0)
            text = f.read().strip()
            if text.isdigit():
                return int(text)
            time.sleep(0.01)
        return None

    def release(self) -> None:
        if self._file is None:
            return
        if os.getpid() == self._pid:  # a forked child closes its copy only; the lock stays its parent's
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
        self._file.close()
        self._file = None
        _HELD_LOCKS.discard(self)

    def _close_in_child(self) -> None:
        if self._file is not None:
            self._file.close()  # closing a duplicate descriptor leaves the parent's flock in place
            self._file = None


def _forget_locks_in_child() -> None:
    for lock in list(_HELD_LOCKS):
        lock._close_in_child()


os.register_at_fork(after_in_child=_forget_locks_in_child)


def _scan_shards(root: Path, skip: set[str], version: int) -> tuple[list[dict[str, Any]], list[tuple[Path, str]]]:
    """Manifest entries for the whole, checksum-clean shard files in `root` not in `skip`, and the bad ones."""
    good, bad = [], []
    for shard_path in sorted(root.glob("shard-*.mpps"), key=lambda p: (_shard_number(p.name) or -1, p.name)):
        if shard_path.name in skip or _shard_number(shard_path.name) is None:
            continue
        try:
            shard = _Shard(shard_path, store_version=version)
            try:
                problems = _check_shard(shard)
            finally:
                shard.close()
        except StoreError as e:
            problems = [str(e)]
        if problems:
            bad.append((shard_path, problems[0]))
        else:
            good.append({"file": shard_path.name, "bytes": shard_path.stat().st_size, "ids": shard.ids})
    return good, bad


def _set_aside(shard_path: Path) -> Path:
    """Rename a damaged shard to `<name>.damaged`: kept for inspection, never listed or adopted."""
    target = shard_path.with_name(shard_path.name + DAMAGED_SUFFIX)
    os.replace(shard_path, target)
    return target


class ScenarioStoreWriter:
    """Appends scenarios to a store in shards, each written atomically; resumes a partial store.

    `add()` returns False for an id already stored, so a re-run over the same inputs only
    writes what is missing. Use as a context manager (or call `close()`) to flush the last shard
    and release the writer lock; StoreLockedError when another process is writing the store.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        shard_size: int = 64,
        codec: str = "raw",
        validate: bool = True,
        info: dict[str, Any] | None = None,
    ):
        self.path = Path(path)
        self.shard_size = shard_size
        self.codec = codec
        self.validate = validate
        self._pending: list[Scenario] = []
        self._lock: _WriterLock | None = None
        if self.path.exists() and not (self.path / "store.json").exists():
            if not self.path.is_dir() or any(p.name != LOCK_FILE for p in self.path.iterdir()):
                raise StoreError(f"{self.path}: exists and is not a ScenarioStore; refusing to write into it")
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock = _WriterLock(self.path)
        try:
            if not (self.path / "store.json").exists():
                _write_manifest(self.path, [], FORMAT_VERSION)  # first, so a store.json never lacks a manifest
                meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **(info or {})}
                _atomic_write_json(self.path / "store.json", meta)
            self.version: int = _read_store_json(self.path)["version"]  # an old store grows in its own format
            self._shards = self._recover()
        except BaseException:
            self._lock.release()
            raise
        self._ids = {i for s in self._shards for i in s["ids"]}

    def _recover(self) -> list[dict[str, Any]]:
        """Manifest shards plus any whole shard written after the last manifest update."""
        for tmp in self.path.glob("*.tmp"):
            tmp.unlink()
        shards = _read_manifest(self.path) if (self.path / "manifest.json").exists() else []
        adopted, damaged = _scan_shards(self.path, {s["file"] for s in shards}, self.version)
        for shard_path, _ in damaged:  # shards are renamed into place whole, so this is damage, not a partial write
            _set_aside(shard_path)  # its scenarios are rewritten by the re-run
        shards += adopted
        _write_manifest(self.path, shards, self.version)
        return shards

    def __contains__(self, scenario_id: str) -> bool:
        return scenario_id in self._ids

    @property
    def num_scenarios(self) -> int:
        return len(self._ids)

    def add(self, scenario: Scenario) -> bool:
        """Queue a scenario (validated first); False when its id is already in the store."""
        if scenario.scenario_id in self._ids:
            return False
        if self.validate:
            scenario.validate()
        self._ids.add(scenario.scenario_id)
        self._pending.append(scenario)
        if len(self._pending) >= self.shard_size:
            self.flush()
        return True

    def extend(self, scenarios: Iterable[Scenario]) -> int:
        return sum(self.add(s) for s in scenarios)

    def flush(self) -> None:
        """Write the queued scenarios as one shard under a number no file uses, then list it in the manifest."""
        if not self._pending:
            return
        if self._lock is None:
            raise StoreError(f"{self.path}: writer already closed")
        on_disk = (_shard_number(p.name) for p in self.path.glob("shard-*"))
        listed = (_shard_number(s["file"]) for s in self._shards)
        number = max((n for n in (*on_disk, *listed) if n is not None), default=-1) + 1
        name = f"shard-{number:05d}.mpps"
        data = encode_shard(self._pending, self.codec, version=self.version)
        _atomic_write_bytes(self.path / name, data)
        self._shards.append({"file": name, "bytes": len(data), "ids": [s.scenario_id for s in self._pending]})
        _write_manifest(self.path, self._shards, self.version)
        self._pending = []

    def close(self) -> None:
        """Flush the last shard and release the writer lock."""
        try:
            if self._lock is not None:
                self.flush()
        finally:
            if self._lock is not None:
                self._lock.release()
                self._lock = None

    def __enter__(self) -> ScenarioStoreWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_store(path: str | os.PathLike[str], scenarios: Iterable[Scenario], **kwargs: Any) -> ScenarioStore:
    """Write scenarios to a store (resuming if it exists) and open it."""
    with ScenarioStoreWriter(path, **kwargs) as writer:
        writer.extend(scenarios)
    return ScenarioStore(path)


# ---- repair -----------------------------------------------------------------------------------------
@dataclass
class RepairReport:
    """What `rebuild_manifest` kept and what it set aside."""

    path: Path
    kept: list[str] = field(default_factory=list)  # shard file names now in the manifest
    set_aside: list[tuple[str, str]] = field(default_factory=list)  # (renamed file, first problem)
    num_scenarios: int = 0
    duplicate_ids: list[str] = field(default_factory=list)


def rebuild_manifest(path: str | os.PathLike[str]) -> RepairReport:
    """Rewrite the manifest from the shards on disk (the shards are the truth), under the writer lock.

    Every shard file is read and checked in full; intact ones are listed in file order, damaged ones
    are renamed to `<name>.damaged` (kept for inspection, never adopted) and reported.
    """
    root = resolve_store_path(path)
    version = _read_store_json(root)["version"]
    lock = _WriterLock(root)
    try:
        for tmp in root.glob("*.tmp"):
            tmp.unlink()
        good, bad = _scan_shards(root, set(), version)
        report = RepairReport(root, kept=[s["file"] for s in good])
        for shard_path, problem in bad:
            report.set_aside.append((_set_aside(shard_path).name, problem))
        _write_manifest(root, good, version)
    finally:
        lock.release()
    ids = [i for s in good for i in s["ids"]]
    report.duplicate_ids = _duplicates(ids)
    report.num_scenarios = len(ids)
    return report
