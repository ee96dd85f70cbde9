"""Localization: Coarse / Fine / Base variants against a Gaussian map."""
from .config import LocalizerConfig  # noqa: F401
from .localizer import VARIANTS, Localizer  # noqa: F401
from .pnp import PnPConfig, solve_pnp  # noqa: F401
from .result import LocalizationResult  # noqa: F401
from .warp_config import WarpConfig  # noqa: F401
