"""priorkit: turn driving logs into ego-centric map priors for mapping and planning models.

For every frame of a log (ego position and heading) priorkit extracts, in the 60 m x 30 m ego window,
the SD vector map (OpenStreetMap), the HD vector map and ground truth (the dataset's own map), satellite
imagery and the rasterized SD map, and writes them as Parquet / MCAP shards with a manifest.

The public API::

    from priorkit import load_config, extract
    config = load_config("examples/pittsburgh/demo.toml")
    print(plan(config))                 # what would be done, per log
    report = extract(config, "out/")    # shards + __priorkit__/manifest.json
    assert validate_dir("out/").ok
"""

from __future__ import annotations

__version__ = "0.1.0"

from priorkit.config import EgoWindow, RunConfig, load_config  # noqa: E402
from priorkit.errors import PriorkitError  # noqa: E402
from priorkit.pipeline import ExtractReport, align, extract, fetch, plan  # noqa: E402
from priorkit.shards.validate import validate_dir  # noqa: E402
from priorkit.priors.base import Absent, ElementSet, EncodedImage, Pose, VectorPrior  # noqa: E402

__all__ = [
    "__version__",
    "EgoWindow",
    "RunConfig",
    "load_config",
    "PriorkitError",
    "ExtractReport",
    "extract",
    "plan",
    "fetch",
    "align",
    "validate_dir",
    "Absent",
    "ElementSet",
    "EncodedImage",
    "Pose",
    "VectorPrior",
]
