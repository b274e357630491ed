"""dbenet_core.gates: each acceptance gate refuses what it is for, and names itself."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.config import ConfigError, GateConfig
from dbenet_core.gates import check_ambiguity, check_gates
from dbenet_core.geometry import make_transform

from terrain import fpfh_config


def test_gates_name_the_failing_gate():
    config = fpfh_config(gates=GateConfig(min_inliers=10, min_fitness=0.2, max_translation=0.5, max_rotation_deg=10.0,
                                          max_ambiguity=0.7))
    step = make_transform(np.eye(3), [0.3, 0.0, 0.0])
    assert check_gates(50, 0.5, 0.01, step, None, config) is None
    assert check_ambiguity(0.7, config) is None
    assert "max_ambiguity" in check_ambiguity(0.75, config)
    assert "min_inliers" in check_gates(5, 0.5, 0.01, step, None, config)
    assert "min_fitness" in check_gates(50, 0.1, 0.01, step, None, config)
    assert "max_inlier_rmse" in check_gates(50, 0.5, 1.0, step, None, config)
    assert "max_translation" in check_gates(50, 0.5, 0.01, step @ step, np.eye(4), config)
    assert check_gates(50, 0.5, 0.01, step @ step, step, config) is None
    turn = make_transform(Rotation.from_euler("z", 15, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
    assert "max_rotation_deg" in check_gates(50, 0.5, 0.01, turn, np.eye(4), config)
    assert check_gates(50, 0.5, 0.01, turn @ step @ step, None, config) is None, "no prior: no jump gates"
    assert "finite" in check_gates(50, np.nan, 0.01, step, None, config)
    assert "finite" in check_gates(50, 0.5, 0.01, np.full((4, 4), np.nan), None, config)
    with pytest.raises(ConfigError, match="max_ambiguity"):
        GateConfig(max_ambiguity=0.0)
