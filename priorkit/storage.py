"""Where runs read and write: local folders and object stores behind one small API, and the output lock.

Every path a user gives for output, cache or input may be a URI (``s3://bucket/prefix``, ``gs://...``,
``file:///...``, whatever ``pyarrow.fs`` resolves, else fsspec); a plain path stays a local folder. This
module is the only one that turns such a string into a filesystem:

- :class:`Location`: a folder (local or a prefix in a bucket) with the few operations the output folder
  needs: read, write once under a final name, list, delete, sha256. On a local folder a file is written
  under a temporary name and renamed; on an object store there is no rename, so a shard is staged in a
  local temporary file and uploaded once under its final key (a multipart upload completes atomically:
  the object appears whole or not at all).
- :class:`OutputLock`: the output folder's exclusive lock. Locally an OS file lock (``flock``); on S3 a lock
  object created with a conditional write (``If-None-Match: *``, through boto3 where it is installed;
  pyarrow has no conditional write), kept alive by a heartbeat; see :class:`OutputLock` for what happens
  on stores without conditional writes.
- :func:`localize_input`: an input file or folder given as a URI, copied once into the local cache (keyed
  by each object's size and modification time) and read from there.
- :class:`CacheStore`: a fetch cache whose ``[cache] dir`` is a URI: a local mirror that downloads an
  entry on first use and uploads what ``priorkit fetch`` adds.
- :class:`ShardCache`: the torch Dataset's bounded local cache of downloaded shards.

Credentials and endpoint come from the standard environment (``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``, ``AWS_REGION`` / ``AWS_DEFAULT_REGION``, profiles,
instance roles; ``AWS_ENDPOINT_URL_S3`` or ``AWS_ENDPOINT_URL`` is passed to pyarrow as
``endpoint_override``, since pyarrow does not read it itself). Nothing here ever puts a credential into a
file, a log line or an error: every URI shown is :func:`redact_uri`-ed (user info and secret-looking query
parameters removed). A :class:`Location` pickles as its URI only, so a Ray worker resolves the filesystem
from its own environment.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import socket
import tempfile
import threading
import time
import urllib.parse
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Iterator

from priorkit.errors import ConfigError, LockedError, PriorkitError

__all__ = [
    "LOCK_NAME",
    "StorageError",
    "OutputLock",
    "Location",
    "location",
    "is_uri",
    "redact_uri",
    "filesystem_for",
    "localize_input",
    "CacheStore",
    "ShardCache",
]

log = logging.getLogger(__name__)

LOCK_NAME = ".priorkit.lock"
_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
_SECRET_PARAM = re.compile(r"(key|secret|token|password|credential|signature|sig)", re.IGNORECASE)
_CHUNK = 8 << 20


class StorageError(PriorkitError):
    """An object store or folder cannot be reached, read or written (the message names the redacted URI)."""


# ------------------------------------------------------------------------------------------- URIs
def is_uri(value: str | os.PathLike[str]) -> bool:
    """True for ``scheme://...`` (``s3://``, ``gs://``, ``file://``, ...); a plain path is not a URI."""
    return isinstance(value, str) and bool(_URI.match(value))


def redact_uri(uri: str) -> str:
    """``uri`` without user info (``s3://KEY:SECRET@bucket`` -> ``s3://***@bucket``) and with the value of
    every secret-looking query parameter replaced by ``***``. Plain paths are returned unchanged."""
    if not is_uri(uri):
        return uri
    parts = urllib.parse.urlsplit(uri)
    netloc = parts.netloc
    if "@" in netloc:
        netloc = "***@" + netloc.rsplit("@", 1)[1]
    query = parts.query
    if query:
        pairs = urllib.parse.parse_qsl(query, keep_blank_values=True)
        query = "&".join(f"{k}={'***' if _SECRET_PARAM.search(k) else v}" for k, v in pairs)
    return urllib.parse.urlunsplit((parts.scheme, netloc, parts.path, query, parts.fragment))


def _s3_endpoint() -> str | None:
    return os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or None


_FS_CACHE: dict[tuple[Any, ...], Any] = {}
_FS_LOCK = threading.Lock()


def filesystem_for(uri_or_path: str | os.PathLike[str]) -> tuple[Any, str]:
    """``(pyarrow.fs.FileSystem, path inside it)`` for a URI or a local path.

    ``s3://bucket/prefix``: :class:`pyarrow.fs.S3FileSystem` with credentials from the environment and
    ``AWS_ENDPOINT_URL_S3`` / ``AWS_ENDPOINT_URL`` as ``endpoint_override``; other schemes through
    :meth:`pyarrow.fs.FileSystem.from_uri`, else through fsspec (wrapped in a ``PyFileSystem``).

    Raises:
        ConfigError: the scheme is known to neither pyarrow nor fsspec (or its fsspec package is missing).
    """
    import pyarrow.fs as pafs

    text = os.fspath(uri_or_path)
    if not is_uri(text):
        return pafs.LocalFileSystem(), str(Path(text).expanduser().absolute())
    parts = urllib.parse.urlsplit(text)
    scheme = parts.scheme.lower()
    if scheme == "file":
        return pafs.LocalFileSystem(), urllib.parse.unquote(parts.path)
    if scheme in ("s3", "s3a") and "@" not in parts.netloc and not parts.query:
        endpoint = _s3_endpoint()
        region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
        key = ("s3", endpoint, region)
        path = (parts.netloc + parts.path).rstrip("/")
        if endpoint is None and region is None:
            try:
                region = pafs.resolve_s3_region(parts.netloc)  # as FileSystem.from_uri does
            except Exception as exc:
                raise StorageError(f"cannot reach {redact_uri(text)} ({_short(exc)}); check the bucket "
                                   "name and the AWS_* credentials in the environment") from None
            key = ("s3", endpoint, region)
        with _FS_LOCK:
            fs = _FS_CACHE.get(key)
            if fs is None:
                kwargs: dict[str, Any] = {}
                if endpoint is not None:
                    kwargs["endpoint_override"] = endpoint
                if region is not None:
                    kwargs["region"] = region
                try:
                    # Delayed open: an object smaller than a part goes up as one PutObject (not a
                    # three-request multipart upload).
                    fs = pafs.S3FileSystem(allow_delayed_open=True, **kwargs)
                except TypeError:  # pyarrow < 15
                    fs = pafs.S3FileSystem(**kwargs)
                _FS_CACHE[key] = fs
        return fs, path
    try:
        fs, path = pafs.FileSystem.from_uri(text)
        return fs, path.rstrip("/")
    except (ValueError, TypeError) as exc:  # ArrowInvalid is a ValueError: a scheme pyarrow lacks
        pa_error = exc
    except OSError as exc:
        raise StorageError(f"cannot open {redact_uri(text)} ({_short(exc)})") from None
    try:
        import fsspec
        from pyarrow.fs import FSSpecHandler, PyFileSystem

        ffs, path = fsspec.core.url_to_fs(text)
    except ImportError:
        raise ConfigError(f"{redact_uri(text)}: pyarrow has no filesystem for {scheme}:// ({_short(pa_error)}) "
                          "and fsspec is not installed; pip install fsspec and its package for this scheme") from None
    except Exception as exc:
        raise ConfigError(f"{redact_uri(text)}: no filesystem for {scheme}:// in pyarrow or fsspec ({_short(exc)}); "
                          "install the fsspec package for this scheme (gcsfs, adlfs, ...)") from None
    return PyFileSystem(FSSpecHandler(ffs)), str(path).rstrip("/")


def _short(exc: BaseException) -> str:
    """An exception's message on one line, any URI in it redacted (AWS SDK messages can quote URLs)."""
    text = " ".join(str(exc).split())[:300]
    return re.sub(r"[A-Za-z][A-Za-z0-9+.-]*://\S+", lambda m: redact_uri(m.group(0)), text)


# --------------------------------------------------------------------------------------- Location
@dataclass(frozen=True)
class Location:
    """A folder: a local directory or a prefix in an object store. Names below it use ``/``.

    ``uri``: what the user gave (a path or a URI). Pickles as ``uri`` alone (the filesystem is resolved
    again, from that process's environment, where it is unpickled).
    """

    uri: str
    _fs_: Any = field(default=None, repr=False, compare=False)
    _root: str = field(default="", repr=False, compare=False)
    _pid: int = field(default=0, repr=False, compare=False)

    def __post_init__(self) -> None:
        fs, root = filesystem_for(self.uri)
        object.__setattr__(self, "_fs_", fs)
        object.__setattr__(self, "_root", root)
        object.__setattr__(self, "_pid", os.getpid())

    def __reduce__(self) -> Any:
        return (Location, (self.uri,))

    @property
    def _fs(self) -> Any:
        """The filesystem, resolved again in a forked child (an S3 client is not shared across a fork)."""
        if self._pid != os.getpid():
            with _FS_LOCK:
                _FS_CACHE.clear()
            self.__post_init__()
        return self._fs_

    @property
    def fs(self) -> Any:
        return self._fs

    @property
    def root(self) -> str:
        """The folder's path inside :attr:`fs` (``bucket/prefix`` on S3)."""
        return self._root

    @property
    def is_local(self) -> bool:
        import pyarrow.fs as pafs

        return isinstance(self._fs, pafs.LocalFileSystem)

    @property
    def local_path(self) -> Path:
        """The local folder (only for local locations)."""
        if not self.is_local:
            raise StorageError(f"{self} is not a local folder")
        return Path(self._root)

    def key(self, name: str = "") -> str:
        return f"{self._root}/{name}" if name else self._root

    def display(self, name: str = "") -> str:
        """What a message shows for ``name`` in this folder: a local path, or the redacted URI."""
        if self.is_local and not is_uri(self.uri):
            return str(Path(self.uri) / name) if name else self.uri
        base = redact_uri(self.uri).rstrip("/")
        return f"{base}/{name}" if name else base

    def __str__(self) -> str:
        return self.display()

    def child(self, name: str) -> "Location":
        if is_uri(self.uri):
            return Location(self.uri.rstrip("/") + "/" + name)
        return Location(str(Path(self.uri) / name))

    # ------------------------------------------------------------------------------- reads
    def _info(self, name: str) -> Any:
        try:
            return self._fs.get_file_info(self.key(name))
        except Exception as exc:
            raise StorageError(f"cannot reach {self.display(name)} ({_short(exc)}); check the URI and the "
                               "credentials in the environment") from None

    def exists(self, name: str = "") -> bool:
        import pyarrow.fs as pafs

        return self._info(name).type != pafs.FileType.NotFound

    def is_file(self, name: str) -> bool:
        import pyarrow.fs as pafs

        return self._info(name).type == pafs.FileType.File

    def size(self, name: str) -> int | None:
        """The file's size in bytes, None where it does not exist."""
        import pyarrow.fs as pafs

        info = self._info(name)
        return info.size if info.type == pafs.FileType.File else None

    def stat(self, name: str) -> tuple[int, int] | None:
        """``(size, mtime_ns)`` of a file, None where it does not exist."""
        import pyarrow.fs as pafs

        info = self._info(name)
        if info.type != pafs.FileType.File:
            return None
        return int(info.size), int(info.mtime_ns or 0)

    def list_files(self, under: str = "", recursive: bool = True) -> dict[str, int]:
        """``{name relative to this folder: size}`` of every file below ``under`` (empty: none there)."""
        import pyarrow.fs as pafs

        base = self.key(under)
        try:
            infos = self._fs.get_file_info(pafs.FileSelector(base, allow_not_found=True, recursive=recursive))
        except Exception as exc:
            raise StorageError(f"cannot list {self.display(under)} ({_short(exc)})") from None
        out: dict[str, int] = {}
        for info in infos:
            if info.type == pafs.FileType.File:
                out[info.path[len(self._root):].lstrip("/")] = int(info.size)
        return out

    def list_dirs(self, under: str = "") -> list[str]:
        """Names of the folders directly below ``under``."""
        import pyarrow.fs as pafs

        try:
            infos = self._fs.get_file_info(pafs.FileSelector(self.key(under), allow_not_found=True))
        except Exception as exc:
            raise StorageError(f"cannot list {self.display(under)} ({_short(exc)})") from None
        return sorted(i.base_name for i in infos if i.type == pafs.FileType.Directory)

    def read_bytes(self, name: str) -> bytes:
        try:
            with self._fs.open_input_stream(self.key(name)) as fh:
                return fh.read()
        except FileNotFoundError:
            raise
        except Exception as exc:
            if self.is_local and not Path(self.key(name)).exists():
                raise FileNotFoundError(self.display(name)) from None
            raise StorageError(f"cannot read {self.display(name)} ({_short(exc)})") from None

    def open_input(self, name: str) -> Any:
        """A seekable binary file (``pyarrow.NativeFile``) for reading ``name``; close it when done."""
        try:
            return self._fs.open_input_file(self.key(name))
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise StorageError(f"cannot open {self.display(name)} ({_short(exc)})") from None

    def source(self, name: str) -> Any:
        """What ``pyarrow.parquet`` / the MCAP reader open for ``name``: the local path (memory-mappable),
        else a seekable remote file."""
        return str(Path(self._root) / name) if self.is_local else self.open_input(name)

    @contextlib.contextmanager
    def reading(self, name: str) -> Iterator[Path]:
        """Yields a local path holding ``name``'s bytes: the file itself locally, else a temporary download
        (removed after the block)."""
        if self.is_local:
            yield Path(self._root) / name
            return
        staging = Path(tempfile.mkdtemp(prefix="priorkit-read-"))
        try:
            path = staging / Path(name).name
            self.download(name, path)
            yield path
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def sha256(self, name: str) -> str:
        """Hex sha256 of a file's content (streamed)."""
        h = hashlib.sha256()
        try:
            with self._fs.open_input_stream(self.key(name)) as fh:
                while chunk := fh.read(_CHUNK):
                    h.update(chunk)
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise StorageError(f"cannot read {self.display(name)} ({_short(exc)})") from None
        return h.hexdigest()

    def download(self, name: str, dest: Path) -> str:
        """Copy ``name`` to the local file ``dest`` (through a temporary file and a rename); its sha256."""
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".part", dir=dest.parent)
        h = hashlib.sha256()
        try:
            with os.fdopen(fd, "wb") as out, self._fs.open_input_stream(self.key(name)) as src:
                while chunk := src.read(_CHUNK):
                    h.update(chunk)
                    out.write(chunk)
            os.replace(tmp, dest)
        except FileNotFoundError:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        except Exception as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if isinstance(exc, PriorkitError):
                raise
            raise StorageError(f"cannot download {self.display(name)} ({_short(exc)})") from None
        return h.hexdigest()

    # ------------------------------------------------------------------------------- writes
    def ensure(self) -> None:
        """Make the folder usable: create it locally; on an object store check that the bucket exists.

        Raises:
            ConfigError: a local path that is (or lies under) a file, or cannot be created; a bucket that
                does not exist or cannot be reached.
        """
        if self.is_local:
            path = Path(self._root)
            if path.exists() and not path.is_dir():
                raise ConfigError(f"--out {self.display()} is a file; pass a folder (it is created if missing)")
            try:
                path.mkdir(parents=True, exist_ok=True)
            except (FileExistsError, NotADirectoryError):
                raise ConfigError(f"--out {self.display()} lies under a file; pass a folder path (it is created if missing)") from None
            except OSError as exc:
                raise ConfigError(f"--out {self.display()} cannot be created ({exc.strerror}); pass a folder you can write") from None
            return
        import pyarrow.fs as pafs

        bucket = self._root.split("/", 1)[0]
        try:
            info = self._fs.get_file_info(bucket)
        except Exception as exc:
            raise ConfigError(f"--out {self.display()}: cannot reach the bucket ({_short(exc)}); check the URI, "
                              "AWS_ENDPOINT_URL and the credentials in the environment") from None
        if info.type == pafs.FileType.NotFound:
            raise ConfigError(f"--out {self.display()}: bucket {bucket!r} does not exist; create it first")

    def write_bytes(self, name: str, data: bytes) -> None:
        """Write a whole file: locally through a temporary name and an atomic rename; on an object store
        as one upload (the object is replaced whole)."""
        if self.is_local:
            from priorkit.shards.files import atomic_write_bytes

            path = Path(self._root) / name
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(path, data)
            return
        try:
            with self._fs.open_output_stream(self.key(name)) as fh:
                fh.write(data)
        except Exception as exc:
            raise StorageError(f"cannot write {self.display(name)} ({_short(exc)})") from None

    @contextlib.contextmanager
    def writing(self, name: str) -> Iterator[Path]:
        """Yields the local path to write ``name`` at; on a clean exit the file is in place under ``name``.

        Locally that is the final path itself (the shard writers write through a temporary name and a
        rename). On an object store it is a local staging file, uploaded once under the final key when the
        block exits without error (one object, whole or absent) and removed in any case; an error inside
        the block uploads nothing.
        """
        if self.is_local:
            path = Path(self._root) / name
            path.parent.mkdir(parents=True, exist_ok=True)
            yield path
            return
        staging = Path(tempfile.mkdtemp(prefix="priorkit-stage-"))
        path = staging / Path(name).name
        try:
            yield path
            self.upload(path, name)
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def upload(self, local: Path, name: str) -> None:
        """Copy the complete local file ``local`` to ``name`` in one upload.

        pyarrow's S3 stream commits what it holds when it is closed, even after an error, so nothing that
        can fail runs while it is open: files up to 256 MiB are read whole first and written in one call
        (one PutObject, or a multipart upload completed at close); larger ones are streamed.
        """
        try:
            size = local.stat().st_size
            if size <= 256 << 20:
                data = local.read_bytes()
                with self._fs.open_output_stream(self.key(name)) as out:
                    out.write(data)
                return
            with open(local, "rb") as src, self._fs.open_output_stream(self.key(name)) as out:
                while chunk := src.read(_CHUNK):
                    out.write(chunk)
        except Exception as exc:
            raise StorageError(f"cannot upload {self.display(name)} ({_short(exc)})") from None

    def delete(self, name: str) -> None:
        """Remove a file (no error where it is gone)."""
        try:
            self._fs.delete_file(self.key(name))
        except FileNotFoundError:
            pass
        except OSError as exc:
            if self.exists(name):
                raise StorageError(f"cannot delete {self.display(name)} ({_short(exc)})") from None


def location(value: "str | os.PathLike[str] | Location") -> Location:
    """A :class:`Location` for a path, a URI or a Location."""
    if isinstance(value, Location):
        return value
    return Location(os.fspath(value))


# ------------------------------------------------------------------------------------------ lock
class OutputLock:
    """The exclusive lock of one output folder, held from :meth:`acquire` to :meth:`release`.

    Use as a context manager. ``what``: the command taking it, written into the lock beside the pid, host
    and start time.

    A local folder: an OS file lock (``fcntl.flock``) on ``.priorkit.lock``. The kernel drops it with the
    process, so a killed run (even ``kill -9``) never leaves a stale lock. ``flock`` is advisory and local:
    it excludes runs on one machine (and on a network file system that supports it); two machines writing
    into one folder of a file system without locking are not excluded.

    An object store (``s3://...``): the lock object ``.priorkit.lock`` under the prefix, created with a
    conditional write (``PutObject`` with ``If-None-Match: *``, through boto3; pyarrow has no conditional
    write): of two runs starting at once exactly one creates it, the other fails with the holder's pid and
    host. The holder rewrites it every ``heartbeat_s`` seconds and deletes it on release. A killed run
    leaves it behind; a lock whose heartbeat is older than ``stale_after_s`` is taken over (deleted, then
    created again conditionally, so two runs taking over at once still exclude each other).

    Where conditional writes are not available (boto3 not installed, another scheme, a store that ignores
    the header) the lock is created by check-then-write and read back after ``settle_s`` to see that it is
    still this run's: that excludes a run started while another holds the lock, but two runs started
    within about ``settle_s`` of each other may both proceed. A warning says so.
    """

    def __init__(
        self,
        out_dir: "Path | str | Location",
        what: str = "extract",
        *,
        heartbeat_s: float = 60.0,
        stale_after_s: float = 600.0,
        settle_s: float = 1.0,
    ):
        self.location = location(out_dir)
        self.path = Path(self.location.root) / LOCK_NAME if self.location.is_local else None
        self.what = what
        self.heartbeat_s = heartbeat_s
        self.stale_after_s = stale_after_s
        self.settle_s = settle_s
        self.conditional: bool | None = None  # how the remote lock was taken (None: local or not held)
        self._fd: int | None = None
        self._token: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------------------- local
    def _acquire_local(self) -> None:
        assert self.path is not None
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise ConfigError(f"cannot create the lock file {self.path} ({exc.strerror}); check --out") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = _holder_words(_read_fd(fd))
            os.close(fd)
            raise LockedError(
                f"{self.path.parent} is in use by another priorkit run ({holder}); wait for it to finish or "
                "choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(self._info()) + "\n").encode(), 0)
        self._fd = fd

    def _info(self) -> dict[str, Any]:
        now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        info: dict[str, Any] = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.what, "since_utc": now}
        if self._token is not None:
            info.update(token=self._token, heartbeat_unix=time.time())
        return info

    # ------------------------------------------------------------------------------ remote
    def _s3_client(self) -> Any:
        """A boto3 S3 client from the environment, or None (boto3 missing, or not an s3:// location)."""
        if urllib.parse.urlsplit(self.location.uri).scheme.lower() not in ("s3", "s3a"):
            return None
        try:
            import boto3
        except ImportError:
            return None
        return boto3.client("s3", endpoint_url=_s3_endpoint())

    def _bucket_key(self) -> tuple[str, str]:
        bucket, _, prefix = self.location.key(LOCK_NAME).partition("/")
        return bucket, prefix

    def _try_create(self, client: Any) -> bool:
        """Create the lock object if absent; True where this run now holds it."""
        body = json.dumps(self._info()).encode()
        if client is not None:
            import botocore.exceptions

            bucket, key = self._bucket_key()
            try:
                client.put_object(Bucket=bucket, Key=key, Body=body, IfNoneMatch="*")
                self.conditional = True
                return True
            except botocore.exceptions.ClientError as exc:
                code = exc.response.get("Error", {}).get("Code", "")
                status = exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode")
                if code in ("PreconditionFailed", "ConditionalRequestConflict") or status in (409, 412):
                    return False
                if code in ("NotImplemented", "InvalidArgument"):  # a store without conditional writes
                    log.warning("%s does not support conditional writes; the output lock falls back to "
                                "check-then-write", self.location.display())
                else:
                    raise StorageError(f"cannot create the lock {self.location.display(LOCK_NAME)} "
                                       f"({code or status}); check the credentials in the environment") from None
            except botocore.exceptions.BotoCoreError as exc:
                raise StorageError(f"cannot create the lock {self.location.display(LOCK_NAME)} ({_short(exc)})") from None
        # check-then-write, read back after a moment
        self.conditional = False
        if self.location.exists(LOCK_NAME):
            return False
        self.location.write_bytes(LOCK_NAME, body)
        time.sleep(self.settle_s)
        return self._holder().get("token") == self._token

    def _holder(self) -> dict[str, Any]:
        try:
            return json.loads(self.location.read_bytes(LOCK_NAME).decode() or "{}")
        except (FileNotFoundError, ValueError, StorageError):
            return {}

    def _acquire_remote(self) -> None:
        self._token = uuid.uuid4().hex
        client = self._s3_client()
        if client is None:
            log.warning("%s: no conditional writes here (boto3 is not installed or the store is not S3); two runs "
                        "started within %.0f s of each other may both write into it", self.location.display(), self.settle_s)
        for attempt in range(2):
            if self._try_create(client):
                break
            holder = self._holder()
            age = time.time() - float(holder.get("heartbeat_unix", 0) or 0)
            if attempt == 0 and holder and age > self.stale_after_s:
                log.warning("%s: taking over a stale lock (%s; no heartbeat for %.0f s: that run died)",
                            self.location.display(), _holder_words(holder), age)
                self.location.delete(LOCK_NAME)
                continue
            raise LockedError(
                f"{self.location.display()} is in use by another priorkit run ({_holder_words(holder)}); wait for it "
                f"to finish, or, if that run died, delete {self.location.display(LOCK_NAME)} (it is taken over "
                f"anyway {self.stale_after_s:.0f} s after its last heartbeat)"
            )
        self._stop.clear()
        self._thread = threading.Thread(target=self._heartbeat, name="priorkit-lock-heartbeat", daemon=True)
        self._thread.start()

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                if self._holder().get("token") != self._token:
                    log.error("%s: the output lock was taken by another run", self.location.display())
                    return
                self.location.write_bytes(LOCK_NAME, json.dumps(self._info()).encode())
            except Exception as exc:  # a transient store error: try again at the next beat
                log.warning("output lock heartbeat failed (%s)", _short(exc))

    # ------------------------------------------------------------------------------- API
    def acquire(self) -> "OutputLock":
        """Take the lock or fail at once.

        Raises:
            LockedError: another run holds it (the message names its pid, host and command).
            ConfigError: the folder cannot hold a lock file.
            StorageError: the store cannot be reached.
        """
        if self.location.is_local:
            self._acquire_local()
        else:
            self._acquire_remote()
        return self

    def release(self) -> None:
        """Drop the lock (a local lock file stays; a lock object is deleted if it is still this run's)."""
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
        if self._token is not None:
            self._stop.set()
            if self._thread is not None:
                self._thread.join(timeout=5)
            try:
                if self._holder().get("token") == self._token:
                    self.location.delete(LOCK_NAME)
            except PriorkitError as exc:
                log.warning("could not delete the output lock %s (%s)", self.location.display(LOCK_NAME), exc)
            self._token = None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.release()


def _read_fd(fd: int) -> dict[str, Any]:
    try:
        return json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        return {}


def _holder_words(info: dict[str, Any]) -> str:
    """'pid N on host H, command since T' from a lock's content, as far as it can be read."""
    if not info:
        return "holder unknown"
    return f"pid {info.get('pid', '?')} on host {info.get('host', '?')}, {info.get('command', '?')} since {info.get('since_utc', '?')}"


# ----------------------------------------------------------------------------- inputs and caches
def default_cache_dir() -> Path:
    """The local cache for downloaded inputs and shards: ``$PRIORKIT_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/priorkit`` (``~/.cache/priorkit``)."""
    env = os.environ.get("PRIORKIT_CACHE_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "priorkit"


def _uri_digest(uri: str) -> str:
    """A cache folder name for a URI: sha256 of its redacted form (no secret reaches a cache path)."""
    return hashlib.sha256(redact_uri(uri).encode()).hexdigest()[:24]


def localize_input(uri: str, cache_dir: Path | None = None) -> Path:
    """The local copy of an input given as a URI (a file, or a folder: every object under the prefix).

    Copied once into ``<cache_dir>/inputs/<digest of the URI>/``; each file is downloaded again only when
    its size or modification time on the store changed (pyarrow's file info carries no ETag, so size +
    mtime is the key). A plain path is returned unchanged.

    Raises:
        StorageError: the store cannot be reached or read.
        ConfigError: nothing exists at the URI.
    """
    if not is_uri(uri):
        return Path(uri)
    if urllib.parse.urlsplit(uri).scheme.lower() == "file":
        return Path(filesystem_for(uri)[1])
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    import pyarrow.fs as pafs

    fs, path = filesystem_for(uri)
    name = path.rstrip("/").rsplit("/", 1)[-1] or "input"
    dest_root = cache_dir / "inputs" / _uri_digest(uri)
    dest = dest_root / name
    try:
        info = fs.get_file_info(path)
    except Exception as exc:
        raise StorageError(f"cannot reach {redact_uri(uri)} ({_short(exc)})") from None
    if info.type == pafs.FileType.NotFound:
        raise ConfigError(f"input {redact_uri(uri)} does not exist; check the URI")
    if info.type == pafs.FileType.File:
        files = {"": info}
    else:
        infos = fs.get_file_info(pafs.FileSelector(path, recursive=True))
        files = {i.path[len(path):].lstrip("/"): i for i in infos if i.type == pafs.FileType.File}
    index_path = dest_root / ".index.json"
    try:
        index = json.loads(index_path.read_text())
    except (OSError, ValueError):
        index = {}
    changed = False
    src = Location(uri)
    for rel, finfo in sorted(files.items()):
        stamp = f"{finfo.size}:{finfo.mtime_ns or 0}"
        target = dest / rel if rel else dest
        if index.get(rel) == stamp and target.is_file() and target.stat().st_size == finfo.size:
            continue
        src.download(rel, target) if rel else _download_file(fs, path, target, uri)
        index[rel] = stamp
        changed = True
    if changed:
        index_path.parent.mkdir(parents=True, exist_ok=True)
        index_path.write_text(json.dumps(index, sort_keys=True))
        log.info("copied %s into the local cache %s", redact_uri(uri), dest)
    return dest


def _download_file(fs: Any, path: str, dest: Path, uri: str) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".part", dir=dest.parent)
    try:
        with os.fdopen(fd, "wb") as out, fs.open_input_stream(path) as src:
            while chunk := src.read(_CHUNK):
                out.write(chunk)
        os.replace(tmp, dest)
    except Exception as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise StorageError(f"cannot download {redact_uri(uri)} ({_short(exc)})") from None


def ensure_inputs(config: Any) -> None:
    """Make sure every input of ``config`` given as a URI (``config.remote_inputs``: local copy -> URI) is
    in its local copy on this machine (a Ray worker on another node copies it here, once).

    Raises:
        StorageError: this machine's copy would land elsewhere (set ``PRIORKIT_CACHE_DIR`` alike on every
            node), or the store cannot be read.
    """
    for local, uri in getattr(config, "remote_inputs", ()) or ():
        got = localize_input(uri)
        if Path(got) != Path(local):
            raise StorageError(f"{redact_uri(uri)} was copied to {got} on this machine, not {local} as on the "
                               "driver; set PRIORKIT_CACHE_DIR to the same folder on every node")


class CacheStore:
    """A fetch cache kept on an object store (``[cache] dir = "s3://bucket/cache"``), mirrored locally.

    Readers and writers of the cache keep working on local files under :attr:`local_dir`; this class
    moves files between that mirror and the store by *cache key*: a ``/``-separated path relative to the
    cache root (``tiles/mapbox/satellite/17/3/5@2x.jpg``, ``osm/roads/<digest>.npz``).

    - :meth:`local_path(key) <local_path>`: the local file for ``key``, downloaded from the store first
      where the mirror lacks it and the store has it (else the path where it would be; check ``exists()``).
    - :meth:`publish(key) <publish>`: upload the local file of ``key`` (after a fetch wrote it); a no-op for
      a local cache.
    - :meth:`pull(prefix) <pull>` / :meth:`push(prefix) <push>`: the same for every file under a prefix
      (pull: what the mirror lacks or holds at another size; push: what the store lacks or holds at another
      size).

    - :meth:`has(key) <has>`: whether the store holds ``key`` (one listing per folder, kept for the
      process: a tile lookup costs no request of its own).

    With a plain path for ``[cache] dir`` the mirror *is* the cache and every call is local.
    :func:`register_cache` makes a store known to the readers of this process (the tile cache asks
    :func:`cache_for` on a local miss).
    """

    def __init__(self, uri: str | Path | None, local_dir: Path | None = None):
        self._listings: dict[str, dict[str, int]] = {}
        self.uri = None if uri is None or not is_uri(os.fspath(uri)) else os.fspath(uri)
        if self.uri is None:
            self.local_dir = Path(local_dir if local_dir is not None else (uri or ".priorkit-cache"))
            self.remote: Location | None = None
        else:
            self.local_dir = Path(local_dir) if local_dir is not None else default_cache_dir() / "mirror" / _uri_digest(self.uri)
            self.remote = Location(self.uri)

    def local_path(self, key: str) -> Path:
        path = self.local_dir / key
        if self.remote is not None and not path.exists() and self.remote.is_file(key):
            self.remote.download(key, path)
        return path

    def has(self, key: str) -> bool:
        if self.remote is None:
            return (self.local_dir / key).exists()
        folder, _, name = key.rpartition("/")
        listing = self._listings.get(folder)
        if listing is None:
            listing = self._listings[folder] = self.remote.list_files(folder, recursive=False)
        return key in listing

    def fetch(self, key: str) -> Path | None:
        """The local file of ``key``, downloaded from the store where the mirror lacks it; None where
        neither has it."""
        path = self.local_dir / key
        if path.exists():
            return path
        if self.remote is not None and self.has(key):
            self.remote.download(key, path)
            return path
        return None

    def publish(self, key: str) -> None:
        if self.remote is not None:
            path = self.local_dir / key
            if path.is_file():
                self.remote.upload(path, key)

    def pull(self, prefix: str = "") -> int:
        """Download every file under ``prefix`` that the mirror lacks (or holds at another size); how many."""
        if self.remote is None:
            return 0
        n = 0
        for rel, size in self.remote.list_files(prefix).items():
            path = self.local_dir / rel
            if Path(rel).name.startswith(".") or (path.is_file() and path.stat().st_size == size):
                continue
            self.remote.download(rel, path)
            n += 1
        return n

    def push(self, prefix: str = "") -> int:
        """Upload every file under ``prefix`` that the store lacks (or holds at another size); how many.
        Hidden files (locks, ``.part`` leftovers) stay local."""
        if self.remote is None:
            return 0
        remote = self.remote.list_files(prefix)
        base = self.local_dir / prefix if prefix else self.local_dir
        n = 0
        if not base.exists():
            return 0
        for path in sorted(p for p in base.rglob("*") if p.is_file()):
            rel = path.relative_to(self.local_dir).as_posix()
            if any(part.startswith(".") for part in Path(rel).parts):
                continue
            if remote.get(rel) == path.stat().st_size:
                continue
            self.remote.upload(path, rel)
            n += 1
        return n

    def __repr__(self) -> str:
        return f"CacheStore({redact_uri(self.uri) if self.uri else str(self.local_dir)!r})"


_CACHES: dict[str, CacheStore] = {}


def register_cache(store: CacheStore) -> None:
    """Make a cache on an object store known to this process's cache readers (no-op for a local one)."""
    if store.remote is not None:
        _CACHES[str(store.local_dir.absolute())] = store


def cache_for(path: Path) -> tuple[CacheStore, str] | None:
    """The registered remote cache whose local mirror holds ``path``, and ``path``'s key in it."""
    text = str(Path(path).absolute())
    for root, store in _CACHES.items():
        if text.startswith(root + os.sep):
            return store, Path(text).relative_to(root).as_posix()
    return None


class ShardCache:
    """A bounded local cache of shards downloaded from a remote output folder (the torch Dataset's).

    Files are content-addressed (``<sha256>.<format>`` under ``cache_dir``), checked against the manifest's
    sha256 as they download, and evicted least recently used once the folder holds more than
    ``max_bytes`` (the file just fetched is never evicted). Shared safely by DataLoader workers (atomic
    renames; an evicted file still open elsewhere stays readable on POSIX). For a local output folder
    :meth:`fetch` returns the shard's own path and nothing is copied.
    """

    def __init__(self, where: Location, cache_dir: Path | None = None, max_bytes: int = 4 << 30):
        self.where = where
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir() / "shards"
        self.max_bytes = int(max_bytes)
        #: Shards this process downloaded (name, in order): for tests and statistics.
        self.downloads: list[str] = []

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["downloads"] = []
        return state

    def fetch(self, name: str, sha256: str, fmt: str) -> Path:
        """The local path of shard ``name`` (downloaded and sha256-checked where not cached yet).

        Raises:
            ShardError: the downloaded bytes do not match ``sha256``.
        """
        if self.where.is_local:
            return self.where.local_path / name
        from priorkit.errors import ShardError

        path = self.cache_dir / f"{sha256}.{fmt}"
        if path.is_file():
            with contextlib.suppress(OSError):
                os.utime(path)
            return path
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        got = self.where.download(name, path)
        self.downloads.append(name)
        if got != sha256:
            path.unlink(missing_ok=True)
            raise ShardError(f"shard {self.where.display(name)}: its sha256 does not match the manifest (the object is "
                             f"damaged); run `priorkit validate {self.where.display()}` and re-extract it")
        self._evict(keep=path)
        return path

    def _evict(self, keep: Path) -> None:
        files = []
        for p in self.cache_dir.iterdir():
            if p.name.startswith(".") or not p.is_file():
                continue
            with contextlib.suppress(OSError):
                st = p.stat()
                files.append((st.st_mtime, st.st_size, p))
        total = sum(s for _, s, _ in files)
        for _, size, p in sorted(files, key=lambda f: f[0]):
            if total <= self.max_bytes:
                break
            if p == keep:
                continue
            with contextlib.suppress(OSError):
                p.unlink()
                total -= size


