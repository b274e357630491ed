"""dbenet_core: DBENet point-cloud registration library (no ROS dependency).

Heavy modules (torch, Open3D) are imported lazily, so ``import dbenet_core.config`` stays cheap.
"""

from importlib import import_module
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "RegistrationConfig": "dbenet_core.config",
    "preset": "dbenet_core.presets",
    "register": "dbenet_core.registration",
    "register_features": "dbenet_core.registration",
    "Features": "dbenet_core.features",
    "RegistrationResult": "dbenet_core.registration",
    "Odometry": "dbenet_core.odometry",
    "OdometryStep": "dbenet_core.odometry",
    "compute_features": "dbenet_core.features",
    "read_points": "dbenet_core.io",
    "load_model": "dbenet_core.checkpoints",
    "import_checkpoint": "dbenet_core.checkpoints",
    "extract_features": "dbenet_core.model.inference",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'dbenet_core' has no attribute {name!r}")
