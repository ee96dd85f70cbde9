"""Mapping: Feature-3DGS training (``build_map``) and the map file (``GaussianMap``)."""
from .build import build_map  # noqa: F401
from .config import TrainConfig, cpu_or_gpu_defaults  # noqa: F401
from .gaussians import GaussianMap  # noqa: F401
from .strategy import DensifyConfig, DensifyStrategy  # noqa: F401
