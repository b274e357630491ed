"""The DBENet network (SFCN + KPFCN + cross-attention fusion), its FCGF variant and their inputs."""

from dbenet_core.model.config import ModelConfig, ModelConfigError
from dbenet_core.model.dbenet import (
    DBENet,
    FCGF,
    FREEZE_STRATEGIES,
    ModelInput,
    ModelInputError,
    ModelOutput,
    build_model,
    prepare_batch,
)

__all__ = [
    "DBENet",
    "FCGF",
    "FREEZE_STRATEGIES",
    "ModelConfig",
    "ModelConfigError",
    "ModelInput",
    "ModelInputError",
    "ModelOutput",
    "build_model",
    "prepare_batch",
]
