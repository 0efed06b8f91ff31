"""Priors by key: :class:`PriorStore` looks up one frame by (``log_id``, ``timestamp_ns``).

For training codebases that already load their own samples (mmdet3d-style pipelines over nuScenes /
Argoverse 2 infos) and want to add priors to them::

    from priorkit.torch import PriorStore, collate_priors
    store = PriorStore("out/demo", priors=("hd", "sd"))
    sample = store.get(log_id, timestamp_ns)                   # exact, or MissingSampleError
    sample = store.nearest(log_id, timestamp_ns, 50_000_000)   # nearest frame within 50 ms
    batch = collate_priors([sample, ...])

A sample is exactly the dict a :class:`~priorkit.torch.PriorDataset` item is (the same decoding code),
so :func:`~priorkit.torch.collate_priors` and the model take it unchanged.

In memory the store holds only an index of keys: per log, the sorted frame times and, for each, the
(shard, row group, row) it lives in. The index is built from the shards' ``log_id`` and ``timestamp_ns``
columns alone (read with pyarrow, Parquet page checksums verified); no prior is decoded to build it.
Shards are opened lazily, and only the row group a lookup needs is read and decoded; a bounded LRU keeps
``max_open_files`` open files and ``cache_row_groups`` decoded row groups per process. Nothing
unpicklable is held: in a DataLoader worker (fork or spawn) the files are reopened in that process.

Reads Parquet shards (an MCAP-only folder is refused with a message). ``store.get_token(sample_token)``
looks a nuScenes key frame up by its sample token (the ``sample_token`` column of schema v1.1, indexed
with the keys).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from priorkit.errors import MissingSampleError, ShardError
from priorkit.priors.base import PRIOR_NAMES
from priorkit.torch.dataset import PriorDataset

__all__ = ["PriorStore", "MissingSampleError"]

_KEY_COLUMNS = ["log_id", "timestamp_ns"]


def _ms(ns: int) -> str:
    return f"{ns:+,} ns, {ns / 1e6:+.3f} ms"


class PriorStore:
    """Random access to the frames of an output folder by (``log_id``, ``timestamp_ns``).

    Args:
        root_or_manifest: the output folder of ``priorkit extract`` (a local path or a URI), or its ``__priorkit__/manifest.json``.
        priors, max_polylines, decode_images, gt_points, verify_sha256, shard_cache_dir, shard_cache_bytes: as for
            :class:`PriorDataset`
            (a sample is the same dict).
        cache_row_groups: decoded row groups kept per process (LRU), at least 1.
        max_open_files: Parquet files kept open per process (LRU), at least 1.

    Raises:
        ShardError: no manifest, no Parquet shard, an unreadable key column, or the same
            (log_id, timestamp_ns) in two rows (a lookup would be ambiguous).
        SchemaError: as for :class:`PriorDataset`.

    Lookups raise :class:`~priorkit.errors.MissingSampleError` (a ``KeyError`` and a ``PriorkitError``)
    naming the log, the time asked for and the nearest frame's time; ``get_token`` misses name the token.
    """

    def __init__(
        self,
        root_or_manifest: str | Path,
        priors: Sequence[str] = PRIOR_NAMES,
        max_polylines: int | None = None,
        decode_images: bool = True,
        gt_points: int = 20,
        verify_sha256: bool = True,
        cache_row_groups: int = 8,
        max_open_files: int = 16,
        shard_cache_dir: str | Path | None = None,
        shard_cache_bytes: int = 4 << 30,
    ) -> None:
        if cache_row_groups < 1 or max_open_files < 1:
            raise ValueError(f"cache_row_groups and max_open_files must be >= 1, got {cache_row_groups}, {max_open_files}")
        try:
            ds = PriorDataset(
                root_or_manifest,
                priors=priors,
                max_polylines=max_polylines,
                decode_images=decode_images,
                gt_points=gt_points,
                format="parquet",
                verify_sha256=verify_sha256,
                cache_row_groups=cache_row_groups,
                shard_cache_dir=shard_cache_dir,
                shard_cache_bytes=shard_cache_bytes,
            )
        except ShardError as exc:
            if "lists no parquet shard" in str(exc):
                raise ShardError(
                    f"{root_or_manifest} holds no Parquet shard; PriorStore reads Parquet only: "
                    f"re-extract with Parquet output (MCAP shards are read by PriorDataset)"
                ) from None
            raise
        ds._max_open_files = int(max_open_files)
        self._ds = ds
        self.root = ds.root
        self._build_index()

    # ---------------------------------------------------------------------------------- index
    def _build_index(self) -> None:
        import pyarrow.parquet as pq

        ds = self._ds
        unit_of = {key: u for u, key in enumerate(ds.units)}
        logs: list[Any] = []
        tokens: list[Any] = []
        times: list[np.ndarray] = []
        units: list[np.ndarray] = []
        rows: list[np.ndarray] = []
        for s, shard in enumerate(ds.shards):
            try:
                pf = pq.ParquetFile(ds._source(shard), page_checksum_verification=True)
                try:
                    has_token = "sample_token" in pf.schema_arrow.names  # schema v1.1
                    table = pf.read(columns=_KEY_COLUMNS + (["sample_token"] if has_token else []))
                finally:
                    pf.close()
            except Exception as exc:  # a damaged file can make pyarrow raise anything
                raise ShardError(
                    f"shard {shard.path}: its key columns (log_id, timestamp_ns) cannot be read "
                    f"({type(exc).__name__}: {exc}); run `priorkit validate {self.root}`"
                ) from None
            n = table.num_rows
            if n != sum(shard.rows):
                raise ShardError(f"shard {shard.path}: {n} key rows, its footer says {sum(shard.rows)} frames")
            logs.append(table.column("log_id").combine_chunks().dictionary_encode())
            tokens.append(table.column("sample_token").to_pylist() if has_token else [None] * n)
            times.append(table.column("timestamp_ns").to_numpy().astype(np.int64))
            units.append(np.repeat([unit_of[(s, g)] for g in range(len(shard.rows))], shard.rows).astype(np.int32))
            rows.append(np.concatenate([np.arange(r, dtype=np.int32) for r in shard.rows]))
        # log names -> small ints, one vocabulary over all shards
        vocab: dict[str, int] = {}
        log_codes = []
        for arr in logs:
            names = arr.dictionary.to_pylist()
            remap = np.array([vocab.setdefault(name, len(vocab)) for name in names], np.int32)
            log_codes.append(remap[arr.indices.to_numpy(zero_copy_only=False)])
        code = np.concatenate(log_codes) if log_codes else np.zeros(0, np.int32)
        ts = np.concatenate(times)
        unit = np.concatenate(units)
        row = np.concatenate(rows)
        order = np.lexsort((ts, code))  # by log, then time
        code, ts, unit, row = code[order], ts[order], unit[order], row[order]
        dup = np.flatnonzero((np.diff(code) == 0) & (np.diff(ts) == 0))
        names = list(vocab)
        if dup.size:
            i = int(dup[0])
            where = [self._where(int(unit[j]), int(row[j])) for j in (i, i + 1)]
            raise ShardError(
                f"log {names[code[i]]!r} has two frames at timestamp_ns={int(ts[i])} ({where[0]}; {where[1]}): "
                f"a lookup by key would be ambiguous; read {self.root} with PriorDataset or re-extract it"
            )
        bounds = np.searchsorted(code, np.arange(len(names) + 1))
        #: log_id -> (start, end) into the sorted key arrays
        self._logs: dict[str, tuple[int, int]] = {
            name: (int(bounds[c]), int(bounds[c + 1])) for c, name in enumerate(names)
        }
        self._ts, self._unit, self._row = ts, unit, row
        # nuScenes sample tokens (schema v1.1) -> position in the sorted key arrays
        flat_tokens = [tok for part in tokens for tok in part]
        self._tokens: dict[str, int] = {}
        inverse = np.empty_like(order)
        inverse[order] = np.arange(order.size)
        for pos, tok in enumerate(flat_tokens):
            if tok is None:
                continue
            i = int(inverse[pos])
            if tok in self._tokens:
                j = self._tokens[tok]
                raise ShardError(
                    f"sample_token {tok!r} is in two frames ({self._where(int(unit[j]), int(row[j]))}; "
                    f"{self._where(int(unit[i]), int(row[i]))}): a lookup by token would be ambiguous; re-extract {self.root}"
                )
            self._tokens[tok] = i

    def _where(self, unit: int, row: int) -> str:
        s, g = self._ds.units[unit]
        return f"{self._ds.shards[s].name} row group {g} row {row}"

    def __len__(self) -> int:
        return int(self._ts.shape[0])

    def __contains__(self, key: object) -> bool:
        try:
            log_id, t = key  # type: ignore[misc]
            return self._find(str(log_id), int(t))[1]
        except (TypeError, ValueError, MissingSampleError):
            return False

    @property
    def logs(self) -> list[str]:
        """The logs in the store, sorted."""
        return sorted(self._logs)

    def timestamps(self, log_id: str) -> np.ndarray:
        """The frame times of ``log_id``, sorted (int64 ns; a copy)."""
        a, b = self._span(log_id, 0)
        return self._ts[a:b].copy()

    def keys(self) -> list[tuple[str, int]]:
        """Every (log_id, timestamp_ns), sorted by log then time."""
        return [(log, int(t)) for log in self.logs for t in self._ts[slice(*self._logs[log])]]

    # ---------------------------------------------------------------------------------- lookups
    def _span(self, log_id: str, t: int) -> tuple[int, int]:
        span = self._logs.get(log_id)
        if span is None:
            known = self.logs
            shown = ", ".join(repr(k) for k in known[:5]) + (", ..." if len(known) > 5 else "")
            raise MissingSampleError(
                f"log {log_id!r} is not in {self.root} (timestamp_ns={t} asked; it holds {len(known)} log(s): {shown})",
                log_id, t,
            )
        return span

    def _find(self, log_id: str, t: int) -> tuple[int, bool]:
        """(index of the frame of ``log_id`` nearest to ``t`` (ties: the earlier), whether it is exact)."""
        a, b = self._span(log_id, t)
        ts = self._ts
        i = a + int(np.searchsorted(ts[a:b], t))
        if i < b and ts[i] == t:
            return i, True
        if i == a:
            return i, False
        if i == b:
            return b - 1, False
        return (i - 1 if t - ts[i - 1] <= ts[i] - t else i), False

    def _miss(self, log_id: str, t: int, i: int, what: str) -> MissingSampleError:
        near = int(self._ts[i])
        return MissingSampleError(
            f"no frame of log {log_id!r} {what} timestamp_ns={t} in {self.root}; the nearest is at "
            f"timestamp_ns={near} ({_ms(near - t)})",
            log_id, t, near,
        )

    def _sample(self, i: int) -> dict[str, Any]:
        return self._ds.sample(int(self._unit[i]), int(self._row[i]))

    def get(self, log_id: str, timestamp_ns: int) -> dict[str, Any]:
        """The sample of the frame of ``log_id`` at exactly ``timestamp_ns``.

        Raises:
            MissingSampleError: no such frame (the message names the nearest frame's time).
        """
        t = int(timestamp_ns)
        i, exact = self._find(log_id, t)
        if not exact:
            raise self._miss(log_id, t, i, "at")
        return self._sample(i)

    def nearest(self, log_id: str, timestamp_ns: int, tolerance_ns: int) -> dict[str, Any]:
        """The sample of the frame of ``log_id`` nearest in time to ``timestamp_ns`` (ties: the earlier),
        if it is at most ``tolerance_ns`` away.

        Raises:
            MissingSampleError: the log is unknown or its nearest frame is further than the tolerance.
            ValueError: a negative tolerance.
        """
        if tolerance_ns < 0:
            raise ValueError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
        t = int(timestamp_ns)
        i, _ = self._find(log_id, t)
        if abs(int(self._ts[i]) - t) > tolerance_ns:
            raise self._miss(log_id, t, i, f"within {tolerance_ns} ns ({tolerance_ns / 1e6:g} ms) of")
        return self._sample(i)

    @property
    def sample_tokens(self) -> list[str]:
        """The nuScenes sample tokens in the store (schema v1.1 shards of nuScenes key frames), sorted."""
        return sorted(self._tokens)

    def get_token(self, sample_token: str) -> dict[str, Any]:
        """The sample of the nuScenes key frame whose sample token is ``sample_token`` (the ``token`` of
        MapTR's / VAD's nuScenes info records).

        Raises:
            MissingSampleError: no frame has that token (the message says how many tokens the store holds,
                and why there may be none: not nuScenes, or shards of schema v1.0).
        """
        i = self._tokens.get(str(sample_token))
        if i is None:
            held = len(self._tokens)
            why = (
                f"it holds {held} nuScenes sample token(s)"
                if held
                else "it holds no sample token (not nuScenes key frames, or shards of schema v1.0: re-extract them)"
            )
            raise MissingSampleError(
                f"no frame with sample_token {sample_token!r} in {self.root}; {why}", None, None,
                sample_token=str(sample_token),
            )
        return self._sample(i)

    # ---------------------------------------------------------------------------------- caches
    def cache_info(self) -> dict[str, int]:
        """This process's open Parquet files and decoded row groups (each bounded by its setting)."""
        local = self._ds._local
        if local is not None and local.pid != os.getpid():  # a forked copy of another process's state
            local = None
        return {
            "open_files": 0 if local is None else len(local.files),
            "row_groups": 0 if local is None else len(local.blocks),
            "max_open_files": self._ds._max_open_files,
            "cache_row_groups": self._ds.cache_row_groups,
        }

    def __repr__(self) -> str:
        return f"PriorStore({self.root!r}, {len(self)} frames, {len(self._logs)} logs)"
