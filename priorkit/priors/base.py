"""The one interface every prior implements, and what priors return. Pure data, no I/O.

A prior is a :class:`Prior` subclass in ``priorkit/priors/`` named by the :class:`FrameRecord` field it
fills (``hd``, ``sd``, ``satellite``, ``sd_raster``, ``gt``). Per log it is built once from its source
(:meth:`Prior.for_log`: parse, project, index), describes that source for the shard metadata
(:meth:`Prior.describe`), and extracts a whole shard's frames at once (:meth:`Prior.extract`), returning
each frame's value or :class:`Absent` with the reason. The per-log extractor is a loop over the
registered priors (:data:`priorkit.priors.PRIORS`); adding a prior is one new module and one registry
line.

A prior that could not be had (outside the source's coverage, no tile, no HD map, source not configured)
is absent, never filled with zeros and called present.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, ClassVar, TypeVar

import numpy as np

from priorkit.geometry.pose import Pose

if TYPE_CHECKING:
    from priorkit.config import RunConfig
    from priorkit.sources.logs import LogFrames

__all__ = [
    "Absent",
    "Pose",
    "VectorPrior",
    "ElementSet",
    "EncodedImage",
    "NOT_CONFIGURED",
    "PRIOR_NAMES",
    "LogContext",
    "LastAnswer",
    "Prior",
]

_T = TypeVar("_T")

#: The priors in the paper's order, wherever an order is needed (``present`` [B, 4] follows it).
PRIOR_NAMES: tuple[str, ...] = ("hd", "sd", "satellite", "sd_raster")

#: The reason recorded for a prior whose config section is missing.
NOT_CONFIGURED = "not configured"


@dataclass(frozen=True)
class Absent:
    """A prior (or the ground truth) that this frame does not have, and why (one short phrase)."""

    reason: str


@dataclass(frozen=True)
class VectorPrior:
    """Resampled polylines in the ego frame.

    ``points``: [N, P, 2] float32 metres (x forward, y left), P = ``EgoWindow.points_per_polyline``.
    ``classes``: [N] int8 class index (SD classes for the SD prior, map-element classes for the HD prior).
    N may be 0: the prior is present and the window holds nothing. ``offset``: the rigid perturbation
    (x_m, y_m, theta_rad) in the ego frame that was applied to the prior (the HD prior's ``hd_offset``),
    None when none was.
    """

    points: np.ndarray
    classes: np.ndarray
    offset: tuple[float, float, float] | None = None

    @property
    def count(self) -> int:
        """Number of polylines N."""
        return int(self.classes.shape[0])


@dataclass(frozen=True)
class ElementSet:
    """Clipped but not resampled map elements (the ground truth), as coordinates + offsets.

    ``coords``: [V, 2] float32 ego-frame metres. ``offsets``: [M + 1] int64, element m is the polyline
    ``coords[offsets[m]:offsets[m+1]]`` (an element that leaves and re-enters the window is several
    elements). ``classes``: [M] int8 map-element class (0 divider, 1 ped_crossing, 2 boundary).
    """

    coords: np.ndarray
    offsets: np.ndarray
    classes: np.ndarray

    @property
    def count(self) -> int:
        """Number of elements M."""
        return int(self.classes.shape[0])


@dataclass(frozen=True)
class EncodedImage:
    """An encoded H x W x 3 RGB image (``encoding``: "png" or "jpeg")."""

    data: bytes
    encoding: str


@dataclass
class LogContext:
    """What the priors of one log are built from: the run's config, the log's frames, shared sources.

    Priors that read one source (the SD vector and SD raster priors read the OSM roads; the HD prior and
    the ground truth read the HD map) get it through :meth:`shared`, so that it is parsed, projected and
    indexed once per log, however many priors use it.
    """

    config: "RunConfig"
    frames: "LogFrames"
    _shared: dict[str, Any] = field(default_factory=dict, repr=False)

    def shared(self, key: str, build: Callable[[], _T]) -> _T:
        """The log's shared object ``key``, built by ``build()`` on first use."""
        if key not in self._shared:
            self._shared[key] = build()
        return self._shared[key]


class LastAnswer:
    """The answer for the last ``positions`` (a shard's frames) that a shared source computed.

    Two priors that read one source (SD vector and SD raster; HD prior and ground truth) extract the same
    shard one after the other: the second gets the first's gather or crop instead of redoing it.
    """

    def __init__(self) -> None:
        self._entry: tuple[bytes, Any] | None = None

    def get(self, positions: np.ndarray, compute: Callable[[], _T]) -> _T:
        """``compute()``'s value for ``positions`` [F] int64, computed once per distinct array."""
        key = np.asarray(positions, dtype=np.int64).tobytes()
        entry = self._entry  # one tuple, swapped whole: safe with threads too
        if entry is None or entry[0] != key:
            entry = self._entry = (key, compute())
        return entry[1]

    def clear(self) -> None:
        """Forget the last answer."""
        self._entry = None


class Prior(abc.ABC):
    """One prior of one log (or the ground truth): built once per log, extracted a shard at a time.

    ``name``: the :class:`~priorkit.shards.schema.FrameRecord` field it fills, also its key in the shard
    metadata's ``sources``. ``described_by``: the name of another prior whose metadata entry also
    describes this one (the SD raster is drawn from the SD vector prior's source), else None.
    """

    name: ClassVar[str]
    described_by: ClassVar[str | None] = None

    @staticmethod
    @abc.abstractmethod
    def configured(config: "RunConfig") -> bool:
        """Whether the run's config asks for this prior (its section is present)."""

    @classmethod
    @abc.abstractmethod
    def for_log(cls, context: LogContext) -> "Prior":
        """Parse, project and index the prior's source for one log.

        Raises:
            PriorkitError: a source file is missing or malformed (the message names it).
        """

    @abc.abstractmethod
    def describe(self) -> dict[str, Any] | None:
        """The JSON-able shard metadata about this prior's source (None: it adds no entry of its own)."""

    @abc.abstractmethod
    def extract(self, positions: np.ndarray) -> list[Any]:
        """Each value of the frames at ``positions`` [F] (positions in the log's frame arrays), or
        :class:`Absent` with the reason; a list of F, in the order of ``positions``."""
