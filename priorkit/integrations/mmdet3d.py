"""``LoadMapPriors``: add priorkit's priors (and the ego state) to an mmdet3d-style pipeline's ``results``.

In a MapTR / VAD pipeline config (``docs/integrations.md``)::

    custom_imports = dict(imports=["priorkit.integrations.mmdet3d"], allow_failed_imports=False)
    train_pipeline = [..., dict(type="LoadMapPriors", store="out/nuscenes-priors"), ...]

The transform looks the frame up in a :class:`~priorkit.torch.PriorStore` by the keys the info files carry:

- nuScenes: the sample token, ``results["token"]`` (or ``results["sample_idx"]``, which mmdet3d's
  ``get_data_info`` fills with ``info["token"]`` in MapTR and VAD) -> :meth:`PriorStore.get_token`;
- Argoverse 2: ``results["log_id"]`` and ``results["timestamp"]`` in nanoseconds (MapTR's Argoverse 2
  infos: the lidar sweep's time) -> :meth:`PriorStore.nearest` within ``tolerance_ns`` (priorkit's frames
  are at ``t0 + k / rate_hz`` of the log's poses, so a sweep's time is a few ms off the frame's; with
  ``tolerance_ns=0`` the lookup is exact).

It adds the sample's keys (the names of a :class:`~priorkit.torch.PriorDataset` item: ``hd_points``,
``sd_points``, ``hd_mask``, ``satellite``, ``present``, ``absent_reason``, ``gt_points``, ``ego_future``,
``command``, ...) as top-level keys of ``results`` and ``prior_miss`` (None, or why no frame matched).
A miss is no crash: every prior is absent (``present`` all false, N = 0, zero rasters) and
``absent_reason`` gives the miss's message for each, as does ``ego_absent_reason``. The values are the
batch contract's torch tensors, so :func:`~priorkit.torch.collate_priors` stacks them (mmcv's collate
stacks same-shape tensors too; pad N per batch with ``collate_priors``).

When mmdet3d (1.x), mmdet (2.x, which MapTR and VAD use through ``PIPELINES``), mmcv or mmengine is
importable, importing this module registers ``LoadMapPriors`` in its transforms registry; without them it is
a plain callable.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any, Mapping, Sequence


from priorkit.errors import MissingSampleError, PriorkitError
from priorkit.priors.base import PRIOR_NAMES

__all__ = ["LoadMapPriors", "REGISTERED_IN", "register"]

_KEYS = ("auto", "token", "log_id")
#: (module, attribute) of the registries tried, newest API first.
_REGISTRIES = (
    ("mmdet3d.registry", "TRANSFORMS"),  # mmdet3d 1.x
    ("mmdet.datasets.builder", "PIPELINES"),  # mmdet 2.x (MapTR, VAD: mmdet3d 0.17)
    ("mmcv.transforms", "TRANSFORMS"),  # mmcv 2.x
    ("mmengine.registry", "TRANSFORMS"),  # mmengine (the root of the 1.x / 2.x registries)
)


class LoadMapPriors:
    """A pipeline transform: ``results`` -> ``results`` with the frame's priors and ego state added.

    Args:
        store: a :class:`~priorkit.torch.PriorStore`, or the path of an output folder to open one.
        key: "auto" (the sample token where ``results`` has one, else ``log_id`` + ``timestamp``),
            "token" or "log_id".
        tolerance_ns: how far ``timestamp`` may be from the frame's time (``log_id`` lookups).
        priors, max_polylines, decode_images, gt_points: as for :class:`~priorkit.torch.PriorStore`
            (used only when ``store`` is a path).

    Raises:
        ValueError: an unknown ``key``.
        PriorkitError: (on a call) ``results`` has none of the keys ``key`` needs (the message lists them).
    """

    def __init__(
        self,
        store: Any,
        key: str = "auto",
        tolerance_ns: int = 50_000_000,
        priors: Sequence[str] = PRIOR_NAMES,
        max_polylines: int | None = None,
        decode_images: bool = True,
        gt_points: int = 20,
    ) -> None:
        if key not in _KEYS:
            raise ValueError(f"LoadMapPriors key must be one of {', '.join(_KEYS)}, got {key!r}")
        if tolerance_ns < 0:
            raise ValueError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
        from priorkit.torch import PriorStore

        if not isinstance(store, PriorStore):
            store = PriorStore(
                Path(store), priors=priors, max_polylines=max_polylines, decode_images=decode_images,
                gt_points=gt_points,
            )
        self.store, self.key, self.tolerance_ns = store, key, int(tolerance_ns)

    # ---------------------------------------------------------------------------------- keys
    @staticmethod
    def _token(results: Mapping[str, Any]) -> str | None:
        for name in ("token", "sample_idx"):
            value = results.get(name)
            if isinstance(value, str) and value:
                return value
        return None

    def _lookup(self, results: Mapping[str, Any]) -> dict[str, Any]:
        token = self._token(results) if self.key in ("auto", "token") else None
        if token is not None:
            return self.store.get_token(token)
        if self.key == "token":
            raise PriorkitError(
                f"LoadMapPriors(key='token'): results has no 'token' or string 'sample_idx' "
                f"(it has {', '.join(sorted(map(str, results))) or 'no keys'})"
            )
        if "log_id" not in results or "timestamp" not in results:
            raise PriorkitError(
                "LoadMapPriors: results has neither a sample token ('token' / 'sample_idx') nor 'log_id' and "
                f"'timestamp' (ns); it has {', '.join(sorted(map(str, results))) or 'no keys'}"
            )
        try:
            t = int(results["timestamp"])
        except (TypeError, ValueError):
            raise PriorkitError(
                f"LoadMapPriors: results['timestamp'] = {results['timestamp']!r} is not an integer time in ns"
            ) from None
        log_id = str(results["log_id"])
        if self.tolerance_ns == 0:
            return self.store.get(log_id, t)
        return self.store.nearest(log_id, t, self.tolerance_ns)

    def _missing(self, results: Mapping[str, Any], reason: str) -> dict[str, Any]:
        """A sample with every prior, the ground truth and the ego state absent for ``reason``."""
        import torch

        ds = self.store._ds
        p, h, w = ds.points_per_polyline, ds.height, ds.width
        out: dict[str, Any] = {}
        for src in ds.priors:
            if src in ("hd", "sd"):
                out[f"{src}_points"] = torch.zeros((0, p, 2), dtype=torch.float32)
                out[f"{src}_class"] = torch.zeros(0, dtype=torch.int64)
                out[f"{src}_mask"] = torch.zeros(0, dtype=torch.bool)
            else:
                out[src] = torch.zeros((3, h, w), dtype=torch.uint8) if ds.decode_images else None
        out.update(
            gt_points=torch.zeros((0, ds.gt_points, 2), dtype=torch.float32),
            gt_class=torch.zeros(0, dtype=torch.int64),
            gt_mask=torch.zeros(0, dtype=torch.bool),
            gt_present=torch.tensor(False),
            present=torch.zeros(4, dtype=torch.bool),
            absent_reason={k: reason for k in (*PRIOR_NAMES, "gt")},
            frame_index=-1,
            timestamp_ns=-1,
            split=None,
            sample_token=self._token(results),
            ego_future=torch.zeros((0, 2), dtype=torch.float32),
            ego_future_valid=torch.zeros(0, dtype=torch.bool),
            ego_velocity=torch.zeros(2, dtype=torch.float32),
            ego_acceleration=torch.zeros(2, dtype=torch.float32),
            ego_yaw_rate=torch.tensor(0.0, dtype=torch.float32),
            command=None,
            ego_present=torch.tensor(False),
            ego_absent_reason=reason,
        )
        out["log_id"] = results.get("log_id")
        return out

    # ---------------------------------------------------------------------------------- call
    def __call__(self, results: dict[str, Any]) -> dict[str, Any]:
        """Add the frame's sample keys and ``prior_miss`` to ``results`` (in place) and return it."""
        try:
            sample = self._lookup(results)
            miss = None
        except MissingSampleError as exc:
            miss = f"no priorkit frame for this sample: {exc}"
            sample = self._missing(results, miss)
        results.update(sample)
        results["prior_miss"] = miss
        return results

    # mmcv 2.x / mmengine call ``transform``; mmcv 1.x calls ``__call__``
    transform = __call__

    def __repr__(self) -> str:
        return f"LoadMapPriors(store={self.store!r}, key={self.key!r}, tolerance_ns={self.tolerance_ns})"


def register() -> list[str]:
    """Register :class:`LoadMapPriors` in every importable transforms registry; the names of those it is in."""
    found = []
    for module_name, attr in _REGISTRIES:
        try:
            registry = getattr(importlib.import_module(module_name), attr)
        except Exception:  # not installed, or an install that fails to import: then it is a plain callable
            continue
        try:
            registry.register_module(name="LoadMapPriors", module=LoadMapPriors)
        except KeyError:  # already registered (a re-import), or a parent registry that holds it
            pass
        if registry.get("LoadMapPriors") is LoadMapPriors:
            found.append(f"{module_name}.{attr}")
    return found


#: The registries importing this module registered ``LoadMapPriors`` in (empty without mm* packages).
REGISTERED_IN: list[str] = register()
