"""The one error tree of priorkit.

Every error a user can cause (bad config, bad input file, unreachable server, corrupt shard) is a
:class:`PriorkitError`. Each message names the file, frame or URL involved and says what the user can do.
The CLI turns any of them into one line on stderr and a non-zero exit code.
"""

from __future__ import annotations


class PriorkitError(Exception):
    """Root of every error priorkit raises on purpose."""


class ConfigError(PriorkitError):
    """The TOML config (or a CLI flag overriding it) is missing, malformed or inconsistent."""


class InputError(PriorkitError):
    """An input file (log, map, OSM extract) is missing, truncated or malformed."""


class LogError(InputError):
    """A driving log cannot be read: missing columns, NaN poses, no rows."""


class OsmError(InputError):
    """An OpenStreetMap extract cannot be read."""


class MapError(InputError):
    """An HD map file (Argoverse 2 map archive, nuScenes map expansion) cannot be read."""


class SchemaError(PriorkitError):
    """A shard's schema is not one this priorkit can read (unknown major version, missing columns)."""


class ShardError(PriorkitError):
    """A shard or manifest is missing, truncated or does not match its manifest entry."""


class FetchError(PriorkitError):
    """A network fetch (Overpass, XYZ tiles) failed after its retries."""


class AuthError(FetchError):
    """A server refused the credentials (HTTP 401/403). Never retried; the message never holds the token."""


class CacheError(PriorkitError):
    """The on-disk fetch cache is unreadable or an entry fails its sha256 check."""


class LockedError(PriorkitError):
    """Another run holds the output folder's lock (the message names its pid and host)."""


class MissingFetchError(PriorkitError):
    """An extract would miss inputs that ``priorkit fetch`` has not cached (pass --allow-missing to go on)."""


class MissingSampleError(PriorkitError, KeyError):
    """A :class:`priorkit.torch.PriorStore` lookup found no frame for the key (the message names the log,
    the time asked for and the nearest frame's time). A ``KeyError`` too, so ``except KeyError`` works."""

    def __init__(
        self, message: str, log_id: str | None, timestamp_ns: int | None, nearest_ns: int | None = None,
        sample_token: str | None = None,
    ) -> None:
        super().__init__(message)
        self.log_id, self.timestamp_ns, self.nearest_ns = log_id, timestamp_ns, nearest_ns
        self.sample_token = sample_token  # a miss by nuScenes sample token (get_token)

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""

    def __reduce__(self) -> tuple:  # picklable (DataLoader workers send errors to the parent)
        return (type(self), (str(self), self.log_id, self.timestamp_ns, self.nearest_ns, self.sample_token))
