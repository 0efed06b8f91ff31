"""The priors (and the ground truth), one module each, all behind one interface (:class:`Prior`).

:data:`PRIORS` is the registry the per-log extractor loops over, in the paper's order (hd, sd,
satellite, sd_raster) with the ground truth last. A new prior is one new module and one line here (and
its columns in ``schemas/frame.json``).
"""

from __future__ import annotations

from priorkit.priors.base import Absent, LogContext, Prior
from priorkit.priors.ground_truth import GroundTruthPrior
from priorkit.priors.hd_vector import HdVectorPrior
from priorkit.priors.satellite import SatellitePrior
from priorkit.priors.sd_raster import SdRasterPrior
from priorkit.priors.sd_vector import SdVectorPrior

__all__ = ["PRIORS", "Prior", "LogContext", "Absent"]

#: Every prior the extractor knows, by the FrameRecord field it fills.
PRIORS: tuple[type[Prior], ...] = (HdVectorPrior, SdVectorPrior, SatellitePrior, SdRasterPrior, GroundTruthPrior)
