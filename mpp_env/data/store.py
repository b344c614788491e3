"""ScenarioStore: a converted dataset on disk, opened lazily, read by memory-mapped slices.

Layout of a store folder:
  store.json          format name and version (marks the folder as a store)
  manifest.json       the complete shards, their byte sizes and scenario ids (replaced atomically)
  shard-NNNNN.mpps    a shard: 64-byte-aligned raw (or zlib) array blobs, then a JSON footer

A shard is written to a temporary name, fsynced and renamed, and only then listed in the
manifest, so a killed writer leaves every listed shard whole; a re-run adopts any finished shard
the manifest missed, deletes temporaries, and skips scenario ids already stored.
Format chosen by `benchmarks/store.py`: raw memory-mapped blobs read a WOMD-sized scenario in
0.33 ms (median), against 0.56 ms for Arrow IPC record batches and 3.7 ms for npz files; the
zlib codec trades 3.4 ms reads for a smaller store (used for the embedded dataset).
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.data.scenario import ARRAY_FIELDS, SCALAR_FIELDS, Scenario

FORMAT_NAME = "mpp-scenario-store"
FORMAT_VERSION = 1
SHARD_MAGIC = b"MPPSHRD1"
SHARD_END = b"MPPEND01"
_TRAILER = struct.Struct("<QQ8s")  # footer offset, footer length, end magic
_ALIGN = 64
DEFAULT_DATASET_DIR = Path(__file__).resolve().parent / "default"


class StoreError(RuntimeError):
    """A store that cannot be opened or read; the message names the path."""


def resolve_store_path(path_or_name: str | os.PathLike[str]) -> Path:
    """A store folder from a path or a dataset name (`default` = the embedded synthetic set)."""
    if str(path_or_name) == "default":
        return DEFAULT_DATASET_DIR
    return Path(path_or_name)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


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
    except json.JSONDecodeError as e:
        raise StoreError(f"{meta_path}: unreadable store.json ({e})") from e
    if meta.get("format") != FORMAT_NAME:
        raise StoreError(f"{meta_path}: format {meta.get('format')!r} is not {FORMAT_NAME!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise StoreError(
            f"{meta_path}: store version {meta.get('version')!r}, this mpp-env reads version {FORMAT_VERSION}"
        )
    return meta


def _read_footer(path: Path, buf: Any, expected_size: int | None = None) -> dict[str, Any]:
    size = len(buf)
    if expected_size is not None and size != expected_size:
        raise StoreError(f"{path}: shard is {size} bytes, the manifest says {expected_size} (truncated?)")
    if size < len(SHARD_MAGIC) + _TRAILER.size or bytes(buf[: len(SHARD_MAGIC)]) != SHARD_MAGIC:
        raise StoreError(f"{path}: not a shard or truncated (bad header)")
    offset, length, end = _TRAILER.unpack(bytes(buf[size - _TRAILER.size :]))
    if end != SHARD_END or offset + length + _TRAILER.size != size:
        raise StoreError(f"{path}: shard truncated or corrupt (bad trailer)")
    try:
        footer = json.loads(bytes(buf[offset : offset + length]))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(f"{path}: shard footer unreadable ({e})") from e
    if footer.get("version") != FORMAT_VERSION:
        raise StoreError(f"{path}: shard version {footer.get('version')!r}, expected {FORMAT_VERSION}")
    return footer


def encode_shard(scenarios: list[Scenario], codec: str = "raw", level: int = 6) -> bytes:
    """Serialize scenarios into one shard's bytes."""
    if codec not in ("raw", "zlib"):
        raise ValueError(f"unknown codec {codec!r}; use 'raw' or 'zlib'")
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
            pos += len(blob)
        scalars = {f: getattr(sc, f) for f in SCALAR_FIELDS}
        entries.append({"scalars": scalars, "metadata": sc.metadata, "arrays": arrays})
    footer = json.dumps({"version": FORMAT_VERSION, "scenarios": entries}, separators=(",", ":")).encode()
    parts.append(footer)
    parts.append(_TRAILER.pack(pos, len(footer), SHARD_END))
    return b"".join(parts)


class _Shard:
    """One opened shard: its memory map and footer, decoded on first use."""

    def __init__(self, path: Path, expected_size: int | None):
        self.path = path
        try:
            self._file = open(path, "rb")
        except OSError as e:
            raise StoreError(f"{path}: cannot open shard ({e})") from e
        try:
            self.buf = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ) if os.path.getsize(path) else b""
            self.entries = _read_footer(path, self.buf, expected_size)["scenarios"]
        except BaseException:
            self._file.close()
            raise

    def close(self) -> None:
        # Arrays handed out still reference the map; mmap.close would fail, so drop our references only.
        self._file.close()

    def scenario(self, local: int) -> Scenario:
        entry = self.entries[local]
        kwargs: dict[str, Any] = dict(entry["scalars"])
        for name, (offset, nbytes, dtype, shape, codec) in entry["arrays"].items():
            if name not in ARRAY_FIELDS:
                continue
            dt = np.dtype(dtype)
            if codec == "raw":
                arr = np.frombuffer(self.buf, dtype=dt, count=int(np.prod(shape)), offset=offset)
            else:
                arr = np.frombuffer(zlib.decompress(self.buf[offset : offset + nbytes]), dtype=dt)
            kwargs[name] = arr.reshape(shape)
        return Scenario(metadata=dict(entry.get("metadata", {})), **kwargs)


class ScenarioStore:
    """Random access to a converted dataset: `len(store)`, `store[i]`, `store.ids`, iteration.

    Opening reads only `store.json` and `manifest.json`; shards are memory-mapped on first access.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = resolve_store_path(path)
        self.meta = _read_store_json(self.path)
        manifest_path = self.path / "manifest.json"
        try:
            manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {"shards": []}
        except json.JSONDecodeError as e:
            raise StoreError(f"{manifest_path}: unreadable manifest ({e})") from e
        self._shard_info = manifest["shards"]
        counts = np.array([len(s["ids"]) for s in self._shard_info], np.int64)
        self._ends = np.cumsum(counts)
        self.ids: list[str] = [i for s in self._shard_info for i in s["ids"]]
        self._index: dict[str, int] | None = None
        self._shards: dict[int, _Shard] = {}

    def __len__(self) -> int:
        return len(self.ids)

    def _shard(self, k: int) -> _Shard:
        shard = self._shards.get(k)
        if shard is None:
            info = self._shard_info[k]
            shard = self._shards[k] = _Shard(self.path / info["file"], info.get("bytes"))
        return shard

    def __getitem__(self, i: int) -> Scenario:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: index {i} out of range for {n} scenarios")
        i = i % n
        k = int(np.searchsorted(self._ends, i, side="right"))
        local = i - (int(self._ends[k - 1]) if k else 0)
        return self._shard(k).scenario(local)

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


class ScenarioStoreWriter:
    """Appends scenarios to a store in shards, each written atomically; resumes a partial store.

    `add()` returns False for an id already stored, so a re-run over the same inputs only
    writes what is missing. Use as a context manager (or call `close()`) to flush the last shard.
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
        if self.path.exists() and not (self.path / "store.json").exists():
            if not self.path.is_dir() or any(self.path.iterdir()):
                raise StoreError(f"{self.path}: exists and is not a ScenarioStore; refusing to write into it")
        self.path.mkdir(parents=True, exist_ok=True)
        if not (self.path / "store.json").exists():
            meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **(info or {})}
            _atomic_write_json(self.path / "store.json", meta)
        _read_store_json(self.path)
        self._shards = self._recover()
        self._ids = {i for s in self._shards for i in s["ids"]}

    def _recover(self) -> list[dict[str, Any]]:
        """Manifest shards plus any whole shard written after the last manifest update."""
        for tmp in self.path.glob("*.tmp"):
            tmp.unlink()
        manifest_path = self.path / "manifest.json"
        shards = json.loads(manifest_path.read_text())["shards"] if manifest_path.exists() else []
        listed = {s["file"] for s in shards}
        for shard_path in sorted(self.path.glob("shard-*.mpps")):
            if shard_path.name in listed:
                continue
            try:
                with open(shard_path, "rb") as f:
                    footer = _read_footer(shard_path, f.read())
            except StoreError:
                shard_path.unlink()  # a partial shard: its scenarios are rewritten by the re-run
                continue
            ids = [e["scalars"]["scenario_id"] for e in footer["scenarios"]]
            shards.append({"file": shard_path.name, "bytes": shard_path.stat().st_size, "ids": ids})
        _atomic_write_json(manifest_path, {"version": FORMAT_VERSION, "shards": shards})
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
        """Write the queued scenarios as one shard, then list it in the manifest."""
        if not self._pending:
            return
        number = max((int(s["file"][6:11]) for s in self._shards), default=-1) + 1
        name = f"shard-{number:05d}.mpps"
        data = encode_shard(self._pending, self.codec)
        _atomic_write_bytes(self.path / name, data)
        self._shards.append({"file": name, "bytes": len(data), "ids": [s.scenario_id for s in self._pending]})
        _atomic_write_json(self.path / "manifest.json", {"version": FORMAT_VERSION, "shards": self._shards})
        self._pending = []

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> ScenarioStoreWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_store(path: str | os.PathLike[str], scenarios: Iterable[Scenario], **kwargs: Any) -> ScenarioStore:
    """Write scenarios to a store (resuming if it exists) and open it."""
    with ScenarioStoreWriter(path, **kwargs) as writer:
        writer.extend(scenarios)
    return ScenarioStore(path)
