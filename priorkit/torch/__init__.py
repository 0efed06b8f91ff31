"""PyTorch reading of priorkit shards (install the ``torch`` extra).

    from priorkit.torch import PriorDataset, collate_priors, SourceDropout
    ds = PriorDataset("out/demo", priors=("hd", "sd", "satellite", "sd_raster"), max_polylines=128)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, collate_fn=collate_priors, num_workers=2)
    dropout = SourceDropout(p=0.3, seed=0)
    for batch in loader:
        batch = dropout(batch)
    store = PriorStore("out/demo")                 # priors by key, for samples loaded elsewhere
    sample = store.nearest(log_id, timestamp_ns, tolerance_ns=50_000_000)

torch is imported only here (``priorkit.torch``); the rest of priorkit installs and imports without it.
"""

from __future__ import annotations

try:
    import torch  # noqa: F401
except ModuleNotFoundError as exc:  # the torch extra is not installed
    raise ModuleNotFoundError(
        'priorkit.torch needs PyTorch, which the plain install leaves out: pip install -e ".[torch]" in a '
        'checkout (pip install "priorkit[torch]" from a package index)', name="torch"
    ) from exc

from priorkit.torch.dataset import ENCODERS, PriorDataset, PriorIterableDataset, SourceDropout, collate_priors
from priorkit.torch.store import MissingSampleError, PriorStore

__all__ = [
    "PriorDataset", "PriorIterableDataset", "PriorStore", "MissingSampleError", "collate_priors", "SourceDropout",
    "ENCODERS",
]
