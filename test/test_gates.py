"""dbenet_core.gates: each acceptance gate refuses what it is for, and names itself."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.config import ConfigError, GateConfig
from dbenet_core.gates import Evidence, check_gates
from dbenet_core.geometry import make_transform

from terrain import fpfh_config

STEP = make_transform(np.eye(3), [0.3, 0.0, 0.0])
TURN = make_transform(Rotation.from_euler("z", 15, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
GATES = GateConfig(min_inliers=30, min_inliers_with_overlap=8, min_overlap=0.3, min_overlap_points=300,
                   min_fitness=0.2, max_translation=0.5, max_rotation_deg=10.0, max_ambiguity=0.7)
STRONG = Evidence(STEP, num_inliers=50, overlap=0.5, overlap_points=2000, inlier_rmse=0.01, ambiguity=0.1)


def judge(prior: np.ndarray | None = None, **changes) -> str | None:
    return check_gates(dataclasses.replace(STRONG, **changes), prior, fpfh_config(gates=GATES))


def test_an_estimate_with_strong_evidence_passes_every_gate():
    assert judge() is None
    assert judge(ambiguity=0.7) is None, "the ambiguity gate refuses above its value, not at it"
    assert judge(transformation=TURN @ STEP @ STEP) is None, "no prior: no jump gates"
    assert judge(STEP, transformation=STEP @ STEP) is None, "a small jump from the prior"


@pytest.mark.parametrize("changes, gate", [
    ({"overlap": np.nan}, "finite"),
    ({"transformation": np.full((4, 4), np.nan)}, "finite"),
    ({"num_inliers": 5}, "min_inliers"),
    ({"num_inliers": 20, "ambiguity": None}, "min_inliers"),
    ({"num_inliers": 20, "overlap": 0.25}, "min_overlap"),
    ({"num_inliers": 20, "overlap_points": 299}, "min_overlap"),
    ({"overlap": 0.1}, "min_fitness"),
    ({"inlier_rmse": 1.0}, "max_inlier_rmse"),
    ({"ambiguity": 0.75}, "max_ambiguity"),
])
def test_each_gate_refuses_what_it_is_for_and_names_itself(changes, gate):
    reason = judge(**changes)
    assert reason is not None and reason.startswith(f"gate {gate}"), reason


def test_few_correspondences_are_enough_only_with_a_measured_ambiguity_and_a_large_overlap():
    """A wide baseline leaves few descriptor matches but a large refined overlap: 20 inliers pass
    with an overlap of 0.5 when a second search found no pose that explains the clouds as well;
    without that search (a prior, or the ambiguity not measured) 30 are needed."""
    assert judge(num_inliers=20) is None
    assert judge(num_inliers=8) is None
    assert "< 8" in judge(num_inliers=7)
    assert "< 30" in judge(num_inliers=20, ambiguity=None)
    lone = dataclasses.replace(GATES, min_inliers_with_overlap=30)
    assert check_gates(dataclasses.replace(STRONG, num_inliers=20), None, fpfh_config(gates=lone)).startswith("gate min_inliers")


def test_jump_gates_apply_only_with_a_prior():
    assert judge(np.eye(4), transformation=STEP @ STEP).startswith("gate max_translation")
    assert judge(np.eye(4), transformation=TURN).startswith("gate max_rotation_deg")


@pytest.mark.parametrize("field, value", [("max_ambiguity", 0.0), ("min_overlap", 1.5), ("min_fitness", -0.1),
                                          ("min_inliers_with_overlap", -1), ("min_overlap_points", -5)])
def test_gate_config_refuses_values_out_of_range(field, value):
    with pytest.raises(ConfigError, match=field):
        GateConfig(**{field: value})
