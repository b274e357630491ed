"""dbenet_core: DBENet point-cloud registration library (no ROS dependency).

Heavy modules (torch, Open3D) are imported lazily, so ``import dbenet_core.config`` stays cheap.

OpenMP threads: importing this package sets ``OMP_WAIT_POLICY=PASSIVE`` unless the variable is
already set (it only takes effect if torch is imported afterwards). With the default (spinning)
policy, two torch threads on a 2-core machine that runs anything else spin against that work:
describing a KITTI scan took 8.8 to 9.5 s instead of 1.2 to 1.4 s with PASSIVE (the machine
running two other jobs; one thread: 0.9 to 1.1 s either way). Set ``OMP_WAIT_POLICY=ACTIVE``
before the import to opt out on a dedicated machine.
"""

import os
from importlib import import_module

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "RegistrationConfig": "dbenet_core.config",
    "preset": "dbenet_core.config",
    "register": "dbenet_core.registration",
    "RegistrationResult": "dbenet_core.registration",
    "Odometry": "dbenet_core.registration",
    "compute_features": "dbenet_core.registration",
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
