"""dbenet_core: DBENet point-cloud registration library (no ROS dependency).

Heavy modules (torch, Open3D) are imported lazily, so ``import dbenet_core.config`` stays cheap.

Importing the package sets ``OMP_WAIT_POLICY=PASSIVE`` for torch's OpenMP (GNU libgomp, which reads
it when torch loads) unless ``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT`` is already set: threads
waiting at a barrier sleep instead of spinning, so the network does not fall off a cliff when
another process holds a core (docs/benchmarks/threads.md). It has no effect when torch was imported
before dbenet_core.
"""

import os
from importlib import import_module
from typing import Any

if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"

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
