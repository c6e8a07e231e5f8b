"""Relative localization from motion and robot identification (thesis 4.4, 5.2).

solver: the global closed-form start and the exact polish (kernels: its numba Newton kernels);
noise: the pointing-noise model and GLS refinement; lagged: identification by residual and the
arm's lag; online: the localizers the interaction flows feed, one ray and one pose at a time.
"""

from pointd.core.localization.lagged import (
    DEFAULT_LAGS,
    MIN_LAG_WINDOW,
    identify,
    identify_lagged,
    localize_lagged,
    pair_by_time,
)
from pointd.core.localization.noise import PointingNoise, refine_correlated
from pointd.core.localization.online import Identification, MultiLocalizer, OnlineLocalizer
from pointd.core.localization.solver import Estimate, localize, mean_angle, warm_up

__all__ = [
    "DEFAULT_LAGS",
    "MIN_LAG_WINDOW",
    "Estimate",
    "Identification",
    "MultiLocalizer",
    "OnlineLocalizer",
    "PointingNoise",
    "identify",
    "identify_lagged",
    "localize",
    "localize_lagged",
    "mean_angle",
    "pair_by_time",
    "refine_correlated",
    "warm_up",
]
