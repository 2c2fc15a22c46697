"""A chunked, random-access array store for training data (the role zarr plays in UMI).

Layout of a store directory::

    meta.json                 {"format": "bifrost.store", "version": 1, "chunk_len": L,
                               "episode_ends": [...], "arrays": {name: {dtype, shape}},
                               "attrs": {...}}
    <name>/000000.npy         rows [0, L) of array <name>, then 000001.npy, ...

Rows are timesteps, appended episode by episode (Diffusion Policy's ReplayBuffer layout:
``episode_ends[i]`` is one past the last row of episode i). Chunks are plain ``.npy``
files read back memory-mapped, so a random row costs one page-in and nothing needs a
pickle or a third-party format.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path

import numpy as np

from common.errors import ConfigError

__all__ = ["Store", "StoreWriter"]

FORMAT = "bifrost.store"


class StoreWriter:
    """Append episodes to a new store.

    Args:
        path: Directory to create (must not hold a store already unless ``overwrite``).
        chunk_len: Rows per chunk file.
    """

    def __init__(
        self,
        path: str | Path,
        chunk_len: int = 64,
        overwrite: bool = False,
        attrs: dict | None = None,
    ):
        self.path = Path(path)
        if (self.path / "meta.json").exists() and not overwrite:
            raise ConfigError(
                f"{self.path} already holds a store; pass overwrite=True or choose another path"
            )
        self.path.mkdir(parents=True, exist_ok=True)
        self.chunk_len = chunk_len
        self.attrs = dict(attrs or {})
        self.episode_ends: list[int] = []
        self._specs: dict[str, dict] = {}
        self._pending: dict[str, list[np.ndarray]] = {}
        self._written: dict[str, int] = {}  # chunks written per array
        self.rows = 0

    def append_episode(self, arrays: dict[str, np.ndarray]) -> None:
        """Append one episode: arrays with the same number of rows (timesteps)."""
        lengths = {len(a) for a in arrays.values()}
        if len(lengths) != 1:
            raise ConfigError(
                f"episode arrays differ in length: { {k: len(v) for k, v in arrays.items()} }"
            )
        if self._specs and set(arrays) != set(self._specs):
            raise ConfigError(
                f"episode arrays {sorted(arrays)} differ from the store's {sorted(self._specs)}"
            )
        for name, arr in arrays.items():
            arr = np.ascontiguousarray(arr)
            spec = {"dtype": arr.dtype.str, "shape": list(arr.shape[1:])}
            if self._specs.setdefault(name, spec) != spec:
                raise ConfigError(f"array {name!r} is {spec}, the store holds {self._specs[name]}")
            self._pending.setdefault(name, []).append(arr)
        self.rows += lengths.pop()
        self.episode_ends.append(self.rows)
        self._flush(final=False)

    def _flush(self, final: bool) -> None:
        for name, parts in self._pending.items():
            if not parts:
                continue
            buf = np.concatenate(parts) if len(parts) > 1 else parts[0]
            n_full = len(buf) // self.chunk_len
            (self.path / name).mkdir(exist_ok=True)
            for i in range(n_full):
                self._write(name, buf[i * self.chunk_len : (i + 1) * self.chunk_len])
            rest = buf[n_full * self.chunk_len :]
            if final and len(rest):
                self._write(name, rest)
                rest = rest[:0]
            self._pending[name] = [rest] if len(rest) else []

    def _write(self, name: str, rows: np.ndarray) -> None:
        idx = self._written.get(name, 0)
        np.save(self.path / name / f"{idx:06d}.npy", rows)
        self._written[name] = idx + 1

    def close(self) -> Path:
        self._flush(final=True)
        meta = {
            "format": FORMAT,
            "version": 1,
            "chunk_len": self.chunk_len,
            "episode_ends": self.episode_ends,
            "arrays": self._specs,
            "attrs": self.attrs,
        }
        (self.path / "meta.json").write_text(json.dumps(meta, indent=1))
        return self.path

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()


class Store:
    """Read side: ``store.get(name, rows)`` for an int, a slice or an index array."""

    def __init__(self, path: str | Path, cache_chunks: int = 64):
        self.path = Path(path)
        meta_path = self.path / "meta.json"
        if not meta_path.is_file():
            raise ConfigError(
                f"{self.path} is not a store (no meta.json); export one with "
                "`python -m services.policy.dataset`"
            )
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != FORMAT:
            raise ConfigError(f"{meta_path} has format {meta.get('format')!r}, expected {FORMAT!r}")
        self.chunk_len = int(meta["chunk_len"])
        self.episode_ends = np.asarray(meta["episode_ends"], dtype=np.int64)
        self.arrays = {
            k: (np.dtype(v["dtype"]), tuple(v["shape"])) for k, v in meta["arrays"].items()
        }
        self.attrs = meta.get("attrs", {})
        self._cache: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._cache_chunks = cache_chunks

    def __len__(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    def _chunk(self, name: str, idx: int) -> np.ndarray:
        key = (name, idx)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        arr = np.load(self.path / name / f"{idx:06d}.npy", mmap_mode="r")
        self._cache[key] = arr
        if len(self._cache) > self._cache_chunks:
            self._cache.popitem(last=False)
        return arr

    def get(self, name: str, rows) -> np.ndarray:
        if name not in self.arrays:
            raise ConfigError(
                f"array {name!r} is not in {self.path}; arrays: {', '.join(sorted(self.arrays))}"
            )
        if isinstance(rows, (int, np.integer)):
            return np.array(
                self._chunk(name, int(rows) // self.chunk_len)[int(rows) % self.chunk_len]
            )
        idx = (
            np.arange(len(self))[rows]
            if isinstance(rows, slice)
            else np.asarray(rows, dtype=np.int64)
        )
        dtype, shape = self.arrays[name]
        out = np.empty((len(idx), *shape), dtype=dtype)
        for i, r in enumerate(idx):
            out[i] = self._chunk(name, int(r) // self.chunk_len)[int(r) % self.chunk_len]
        return out

    def all(self, name: str) -> np.ndarray:
        """A whole (small) array in memory, e.g. keypoints or q_low."""
        n_chunks = -(-len(self) // self.chunk_len)
        return (
            np.concatenate([np.asarray(self._chunk(name, i)) for i in range(n_chunks)])
            if len(self)
            else np.empty((0, *self.arrays[name][1]), self.arrays[name][0])
        )
