"""The shard writer: one shard of one log extracted, encoded and written, whatever the executor.

:class:`ShardWriter` is the one worker behind both executors (a local pool of forked processes, or Ray
Data actors). Each shard is written under a temporary name and renamed when complete
(:mod:`priorkit.shards.files`); the worker returns the manifest entries, and the driver records them.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from priorkit.config import RunConfig
from priorkit.errors import PriorkitError, ShardError
from priorkit.executors import single_threaded_worker
from priorkit.pipeline.extractor import LogExtractor
from priorkit.pipeline.frames import read_log_frames
from priorkit.pipeline.outdir import presence_of
from priorkit.shards.files import sha256_of_file
from priorkit.shards.manifest import ShardEntry, shard_file_name
from priorkit.storage import Location, location
from priorkit.shards.parquet import write_parquet_shard
from priorkit.shards.schema import PRESENCE_FIELDS, arrow_schema, records_to_table
from priorkit.sources.logs import LogFrames

__all__ = ["ShardResult", "ShardWriter", "write_shard", "local_task", "set_local_writer", "result_to_json", "result_from_row"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ShardResult:
    """What a worker returns for one shard: its entries, or the error that stopped it."""

    log_id: str
    shard_index: int
    entries: tuple[ShardEntry, ...] = ()
    error: str | None = None
    frames: int = 0


def write_shard(extractor: LogExtractor, out_dir: "Path | str | Location", shard_index: int, positions: np.ndarray) -> ShardResult:
    """Extract and write one shard in every configured format; its entries, or the error.

    Each file is written once under its final name (:meth:`priorkit.storage.Location.writing`: a rename on
    disk, one upload on an object store), its size and sha256 taken from the bytes written.
    """
    out = location(out_dir)
    frames = extractor.frames
    config = extractor.config
    try:
        records = extractor.records(positions)
        metadata = extractor.metadata()
        schema = arrow_schema(config.window.points_per_polyline, metadata)
        table = records_to_table(records, schema)
        presence = presence_of([r.presence() for r in records], [r.reasons() for r in records], PRESENCE_FIELDS)
        entries = []
        for fmt in config.output.format:
            name = shard_file_name(frames.log_id, shard_index, fmt, config.output.format)
            with out.writing(name) as path:
                if fmt == "parquet":
                    write_parquet_shard(table, path)
                else:
                    from priorkit.shards.mcap import write_mcap_shard

                    write_mcap_shard(table, metadata, path)
                digest, size = sha256_of_file(path), path.stat().st_size
            entries.append(
                ShardEntry(
                    name=name,
                    format=fmt,
                    log_id=frames.log_id,
                    shard_index=shard_index,
                    frames=len(records),
                    sha256=digest,
                    bytes=size,
                    first_frame_index=records[0].frame_index,
                    last_frame_index=records[-1].frame_index,
                    presence=presence,
                )
            )
        return ShardResult(frames.log_id, shard_index, tuple(entries), frames=len(records))
    except PriorkitError as exc:
        return ShardResult(frames.log_id, shard_index, error=str(exc))
    except Exception as exc:  # never crash the run for one shard
        log.debug("shard %s/%d failed", frames.log_id, shard_index, exc_info=True)
        return ShardResult(frames.log_id, shard_index, error=f"{type(exc).__name__}: {exc}")


class ShardWriter:
    """Writes shards of any log: builds a log's sources once and keeps them while its shards come.

    The one worker behind both executors. Locally it is created in the driver with every log's frames
    (forked workers inherit them); on Ray each worker actor creates its own and reads a log's frames
    from its config entry when it first meets the log. A log whose sources cannot be built fails each of
    its shards with that error, built once.
    """

    def __init__(self, config: RunConfig, out_dir: "str | Path | Location", frames_by_log: dict[str, LogFrames] | None = None) -> None:
        self.config = config
        self.out_dir = location(out_dir)
        if frames_by_log is None:  # a Ray worker, perhaps on another machine: inputs and cache come to it
            from priorkit.storage import ensure_inputs

            ensure_inputs(config)
            if config.cache.uri is not None:
                from priorkit.pipeline.run import _use_remote_cache

                _use_remote_cache(config)
        self.frames_by_log = dict(frames_by_log or {})
        self._log_id: str | None = None
        self._extractor: LogExtractor | PriorkitError | None = None

    def _frames(self, log_id: str, entry: str | None) -> LogFrames:
        if log_id not in self.frames_by_log:
            if entry is None:
                raise ShardError(f"log {log_id}: its frames are not known to this worker")
            found = {f.log_id: f for f in read_log_frames(self.config, Path(entry))}
            if log_id not in found:
                raise ShardError(f"log {log_id} is no longer in {entry}; rerun extract")
            self.frames_by_log = found  # one entry's logs at a time
        return self.frames_by_log[log_id]

    def _extractor_for(self, log_id: str, entry: str | None) -> LogExtractor:
        if self._log_id != log_id:
            self._log_id = log_id
            try:
                self._extractor = LogExtractor.for_log(self.config, self._frames(log_id, entry))
            except PriorkitError as exc:
                self._extractor = exc
        if isinstance(self._extractor, PriorkitError):
            raise self._extractor
        assert self._extractor is not None
        return self._extractor

    def write(self, log_id: str, shard_index: int, positions: np.ndarray, entry: str | None = None) -> ShardResult:
        """Write one shard; never raises (the error is in the result)."""
        try:
            extractor = self._extractor_for(log_id, entry)
        except PriorkitError as exc:
            return ShardResult(log_id, shard_index, error=str(exc))
        except Exception as exc:  # reported by the driver, never lost
            log.debug("log %s: building its sources failed", log_id, exc_info=True)
            return ShardResult(log_id, shard_index, error=f"{type(exc).__name__}: {exc}")
        return write_shard(extractor, self.out_dir, shard_index, np.asarray(positions, dtype=np.int64))

    def __call__(self, row: dict[str, Any]) -> dict[str, Any]:
        """The Ray task body: a task row in, a JSON result row out.

        A task Ray runs again (its worker process or node died) first looks for the files of its shard: if
        an earlier attempt finished them (the driver removed every stale file of a shard it redoes before
        the run, so any file there now is this run's), their entries are returned and nothing is written
        twice. A half-written file cannot be there: each is one atomic rename or one completed upload.
        """
        single_threaded_worker()
        log_id, shard_index = row["log_id"], int(row["shard_index"])
        result = self.finished(log_id, shard_index)
        if result is None:
            result = self.write(log_id, shard_index, row["positions"], row["entry"])
        return {"result": json.dumps(result_to_json(result))}

    def finished(self, log_id: str, shard_index: int) -> ShardResult | None:
        """The result of a shard whose every file is already in the folder, whole and this run's, else None."""
        from priorkit.pipeline.outdir import _entry_from_file

        entries = []
        formats = tuple(self.config.output.format)
        for fmt in formats:
            name = shard_file_name(log_id, shard_index, fmt, formats)
            if not self.out_dir.is_file(name):
                return None
            with self.out_dir.reading(name) as path:
                entry = _entry_from_file(path, fmt, self.config.config_hash(), log_id, shard_index, name)
            if entry is None:
                return None
            entries.append(entry)
        log.info("shard %s/%d: finished by an earlier attempt of this task; not written again", log_id, shard_index)
        return ShardResult(log_id, shard_index, tuple(entries), frames=entries[0].frames)


_WRITER: ShardWriter | None = None  # the driver's writer, inherited by forked local workers


def set_local_writer(writer: ShardWriter | None) -> None:
    """Set the writer that :func:`local_task` uses (before forking the local workers)."""
    global _WRITER
    _WRITER = writer


def local_task(task: tuple[str, int, np.ndarray]) -> ShardResult:
    if _WRITER is None:  # pragma: no cover - extract() sets it before any task runs
        raise RuntimeError("no shard writer: tasks run only inside extract()")
    return _WRITER.write(*task)


def result_to_json(result: ShardResult) -> dict[str, Any]:
    return {
        "log_id": result.log_id,
        "shard_index": result.shard_index,
        "entries": [dataclasses.asdict(e) for e in result.entries],
        "error": result.error,
        "frames": result.frames,
    }


def result_from_row(row: dict[str, Any]) -> ShardResult:
    data = json.loads(row["result"])
    return ShardResult(
        log_id=data["log_id"],
        shard_index=data["shard_index"],
        entries=tuple(ShardEntry(**e) for e in data["entries"]),
        error=data["error"],
        frames=data["frames"],
    )
