"""Configuration: presets, their one place of defaults, and ``--preset auto``'s choice."""

from __future__ import annotations

import numpy as np
import pytest

from dbenet_core.config import ConfigError, RegistrationConfig
from dbenet_core.errors import InputError
from dbenet_core.io import read_points
from dbenet_core.presets import INDOOR_MAX_EXTENT, choose_preset, preset


def test_auto_preset_is_outdoor_for_a_kitti_scan_and_indoor_for_a_3dmatch_fragment(shared_data):
    scan = read_points(shared_data / "kitti" / "seq00_000000_000001" / "000000.bin")
    fragment = read_points(shared_data / "3dmatch" / "redkitchen_0_5" / "cloud_bin_0.npy")
    outdoor, indoor = choose_preset(scan), choose_preset(fragment)
    assert outdoor.name == "outdoor" and outdoor.extent > INDOOR_MAX_EXTENT
    assert indoor.name == "indoor" and indoor.extent < INDOOR_MAX_EXTENT and indoor.spacing < 0.05
    assert choose_preset(fragment, scan).name == "outdoor", "a pair is as large as its larger cloud"
    assert indoor.describe().startswith("indoor (auto: extent 4")


def test_auto_preset_reads_sparse_small_clouds_as_outdoor_and_ignores_stray_points():
    rng = np.random.default_rng(0)
    room = rng.uniform(0.0, 4.0, (20000, 3))
    assert choose_preset(room).name == "indoor"
    assert choose_preset(np.vstack([room, [[500.0, 0.0, 0.0]]])).name == "indoor", "one stray point is not the extent"
    assert choose_preset(rng.uniform(0.0, 10.0, (300, 3))).name == "outdoor", "points 1 m apart"
    with pytest.raises(ConfigError, match="at least 2 finite points"):
        choose_preset(np.full((5, 3), np.nan))


def test_configuration_errors_are_input_errors():
    with pytest.raises(InputError, match="unknown preset"):
        preset("underwater")


@pytest.mark.parametrize("section, values", [("match", {"num_keypoints": 0}), ("match", {"num_keypoints": -5}),
                                             ("descriptor", {"threads": 0}), ("descriptor", {"threads": "2"})])
def test_counts_in_the_configuration_are_none_or_positive(section, values):
    """0 means "all" / "torch's default" only as a node parameter; in the configuration it is an error."""
    with pytest.raises(ValueError, match="at least 1"):
        RegistrationConfig.from_dict({section: values})


@pytest.mark.parametrize("field, value", [
    ("gap_periods", 0.0), ("jump_sigmas", -1.0), ("keyframe_rotation_deg", 0.0), ("blind_speed", -1.0),
    ("blind_acceleration", float("nan")), ("step_sigma_fraction", -0.1), ("min_information_share", 1.0),
    ("min_information_share", -0.01), ("max_correction_deg", -5.0), ("tracking", "kalman"),
])
def test_odometry_config_refuses_out_of_range_values_naming_the_field(field, value):
    from dbenet_core.config import OdometryConfig

    with pytest.raises(ConfigError, match=f"odometry.{field}"):
        OdometryConfig(**{field: value})
