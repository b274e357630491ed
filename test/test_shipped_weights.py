"""The shipped DBENet weights (dbenet_core/model/weights) on real pairs: floors on the inlier ratio,
ceilings on the rotation / translation error, with each pair's preset and RANSAC only (no ICP).

Two things are under test: the network alone (FPFH weight 0: ``LIMITS``, ``HILTI_MEAN_INLIER_RATIO_FLOOR``)
and the descriptor as registration uses it (the model's own FPFH weight and learned FPFH head, indoor
0.95, outdoor 0.9: ``FUSED_LIMITS``).

The limits below were measured with ``scripts/measure_shipped_weights.py --fused [--untrained]``
(2026-12-17 on 2 CPU cores, seed 0). Network-alone limits are set with a margin of 2-3x; the fused
floors halfway (in ratio) between the trained and the untrained fused figures, because FPFH alone
carries an untrained network's fusion through every pair (a ceiling on the pose error cannot tell
them apart; the inlier ratio can). Indoor: indoor.safetensors sha256 45fdc35e9580a088... of commit
9e6668e (FPFH weight 0); since 2026-12-18 72add91833307b37..., the same network with a learned FPFH
head at weight 0.95 (docs/MODELS.md, "The indoor model"). Outdoor: 269e0fcf3dd7faee..., the fine-tuned model of 2026-12-17 (step 2300)
(docs/MODELS.md), FPFH weight 0.9 since commit ad8170e; since 2026-12-18 738f8cff93f3b34b..., the
same network with a learned FPFH head trained on synthetic LiDAR only, at 0.9. When the weights change, run that
script, put the new figures here with the date and the commit, and say them in the commit message.
The figures each pair measured (IR, RE deg, TE m; untrained = a random-init network of the same
configuration, ``--untrained``); keypoints are voxel centroids since the same commit (the indoor
fragments hold one point per voxel, so their figures did not move; the outdoor network-alone ones
moved by under 1 %):

    network alone         shipped                  untrained
    geotransformer_demo   0.0509  1.33  0.021      0.0132  140    4.13
    redkitchen_5_to_0     0.0499  2.40  0.052      0.0180  62.1   1.17
    kitti_1_to_0          0.5175  0.132 0.031      0.1279  3.96   0.97
    hilti_21_to_20        0.3095  0.450 0.136      0.0565  14.0   0.80
    hilti_25_to_24        0.1595  1.02  0.228      0.0447  15.2   2.39
    hilti_29_to_28        0.0886  20.0  1.55       0.0305  20.0   1.55

    fused (indoor 0.95 with its head, outdoor 0.9 with its head)
                          shipped                  untrained (network and head)
    geotransformer_demo   0.2274  2.64  0.051      0.1792  2.66   0.065
    redkitchen_5_to_0     0.3347  2.83  0.033      0.2473  1.26   0.040
    kitti_1_to_0          0.7466  0.185 0.048      0.6040  0.132  0.092
    hilti_21_to_20        0.7597  0.667 0.094      0.5596  0.290  0.106
    hilti_25_to_24        0.5205  0.764 0.093      0.2987  1.58   0.072
    hilti_29_to_28        0.5527  0.997 0.072      0.3308  0.750  0.200

(the untrained networks are drawn from one seeded stream, indoor first. Before the outdoor head,
fused with plain FPFH: shipped 0.5967 / 0.5342 / 0.3004 / 0.2934, untrained 0.3542 / 0.3181 /
0.1653 / 0.1750 on KITTI and the three Hilti pairs.)

RANSAC seeds 1-4 gave 0.75-3.9 deg / 2-5 cm (geotransformer), 1.3-10.5 deg / 5-46 cm (redkitchen:
seeds 1 and 2 fail) and 0.09-0.31 deg / 3-13 cm (KITTI) with the network alone; the test uses the
presets' seed 0.

Untrained weights fail every non-xfail limit test (network alone: IR 0.0132 / 0.0180 / 0.1279 / 0.0565
/ 0.0447 / Hilti mean 0.044 under floors 0.025 / 0.029 / 0.26 / 0.15 / 0.08 / 0.09; fused: 0.179 / 0.247 /
0.604 / 0.560 / 0.299 / 0.331 under 0.20 / 0.285 / 0.67 / 0.65 / 0.39 / 0.42). The fused floors of
the models with a head sit at the geometric mean of trained and untrained: the head's margin over
its untrained start is smaller at the recorded pose (an untrained head on multi-radius FPFH is
already good there). Run another checkpoint under these tests the same way:
``DBENET_TEST_MODEL_INDOOR=path.safetensors DBENET_TEST_MODEL_OUTDOOR=path.safetensors pytest test/test_shipped_weights.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from shipped_weights_pairs import PAIRS, FeatureCache, measure

# pair -> (inlier ratio floor, rotation error ceiling deg, translation error ceiling m)
LIMITS = {
    "geotransformer_demo": (0.025, 8.0, 0.06),
    "redkitchen_5_to_0": (0.029, 8.0, 0.15),
    "kitti_1_to_0": (0.26, 0.8, 0.15),
    "hilti_21_to_20": (0.15, 2.3, 0.25),
    "hilti_25_to_24": (0.08, 2.1, 0.46),
}
# The descriptor as registration uses it (the network fused with its learned FPFH head, indoor at 0.95,
# outdoor at 0.9): pair ->
# (inlier ratio floor, rotation ceiling deg, translation ceiling m); it registers all three Hilti pairs.
FUSED_LIMITS = {
    "geotransformer_demo": (0.20, 6.0, 0.15),
    "redkitchen_5_to_0": (0.285, 6.0, 0.15),
    "kitti_1_to_0": (0.67, 0.8, 0.15),
    "hilti_21_to_20": (0.65, 2.6, 0.15),
    "hilti_25_to_24": (0.39, 2.2, 0.3),
    "hilti_29_to_28": (0.42, 1.6, 0.31),
}
# The shipped outdoor network alone registers two of the three Hilti pairs without ICP (FPFH with the
# same settings reaches 0.74-0.91 deg / 11-14 cm on all three); its inlier ratio on them is well above
# an untrained network's (mean 0.186 against 0.044; the previous model's 0.077).
HILTI_MEAN_INLIER_RATIO_FLOOR = 0.09
# What "registered" means for the Hilti pairs until ceilings are measured (xfail until then).
HILTI_SUCCESS = (5.0, 0.5)

PAIR_BY_NAME = {pair.name: pair for pair in PAIRS}
HILTI_PAIRS = [pair.name for pair in PAIRS if pair.name.startswith("hilti_")]
HILTI_UNREGISTERED = [name for name in HILTI_PAIRS if name not in LIMITS]


@pytest.fixture(scope="module")
def figures(shared_data, one_torch_thread):
    """The figures of each pair, measured once per module with each cloud described once (about 15 s
    on 2 idle cores), with one torch thread (the presets' threads=1; restored afterwards)."""
    cache = FeatureCache(shared_data)
    measured = {}

    def of(name: str, fused: bool = False):
        if (name, fused) not in measured:
            measured[name, fused] = measure(PAIR_BY_NAME[name], cache, fused)
        return measured[name, fused]

    return of


@pytest.mark.parametrize("name", sorted(LIMITS))
def test_shipped_weights_register_the_real_pair_within_the_measured_limits(figures, name):
    floor, max_rotation_deg, max_translation = LIMITS[name]
    got = figures(name)
    summary = (f"{name} with {got.model}: IR {got.inlier_ratio:.4f} (floor {floor}), RE {got.rotation_error_deg:.2f} "
               f"deg (ceiling {max_rotation_deg}), TE {got.translation_error_m:.3f} m (ceiling {max_translation})")
    assert got.inlier_ratio >= floor, summary
    assert got.rotation_error_deg <= max_rotation_deg, summary
    assert got.translation_error_m <= max_translation, summary


@pytest.mark.parametrize("name", sorted(FUSED_LIMITS))
def test_the_shipped_descriptor_as_registration_uses_it_registers_the_real_pair(figures, name):
    floor, max_rotation_deg, max_translation = FUSED_LIMITS[name]
    got = figures(name, fused=True)
    summary = (f"{name} fused, with {got.model}: IR {got.inlier_ratio:.4f} (floor {floor}), RE "
               f"{got.rotation_error_deg:.2f} deg (ceiling {max_rotation_deg}), TE {got.translation_error_m:.3f} m "
               f"(ceiling {max_translation})")
    assert got.inlier_ratio >= floor and got.accepted, summary
    assert got.rotation_error_deg <= max_rotation_deg and got.translation_error_m <= max_translation, summary
    assert got.inlier_ratio > figures(name).inlier_ratio, "the fusion must add to the network alone"


# A re-posed source (yaw 137 deg, 3.6 m shift): the fused outdoor descriptor measured 0.26-0.80 deg /
# 0.07-0.11 m, 60-155 inliers, IR 0.29-0.48 on these pairs (251 deg: up to 1.22 deg / 0.20 m); the
# network alone registers 15 of 120 such Hilti trials on the yardstick (docs/MODELS.md), and fails all
# four here (a checkpoint with FPFH weight 0 under DBENET_TEST_MODEL_OUTDOOR).
RE_POSED = (137.0, (3.0, -2.0))
RE_POSED_LIMITS = (2.5, 0.4, 0.14)  # rotation deg, translation m, inlier ratio floor


def assert_registers_re_posed(shared_data, name: str, T_moved: np.ndarray, limits: tuple[float, float, float]) -> None:
    """The shipped descriptor registers pair ``name`` with its source moved by ``T_moved``, accepted,
    within ``limits`` (rotation deg, translation m ceilings, inlier ratio floor)."""
    got = measure(PAIR_BY_NAME[name], FeatureCache(shared_data), fused=True, T_moved=T_moved)
    max_rotation_deg, max_translation, floor = limits
    summary = (f"{name} re-posed: RE {got.rotation_error_deg:.2f} deg, TE {got.translation_error_m:.3f} m, "
               f"IR {got.inlier_ratio:.3f}, accepted {got.accepted}")
    assert got.accepted and got.inlier_ratio >= floor, summary
    assert got.rotation_error_deg <= max_rotation_deg and got.translation_error_m <= max_translation, summary


@pytest.mark.parametrize("name", sorted(name for name in FUSED_LIMITS if PAIR_BY_NAME[name].preset == "outdoor"))
def test_the_shipped_outdoor_descriptor_registers_the_pair_at_another_yaw_and_place(shared_data, one_torch_thread, name):
    from scipy.spatial.transform import Rotation

    yaw_deg, shift = RE_POSED
    T_moved = np.eye(4)
    T_moved[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T_moved[:2, 3] = shift
    assert_registers_re_posed(shared_data, name, T_moved, RE_POSED_LIMITS)


# A re-posed 3DMatch source (117 deg about a tilted axis through its centroid, so that the frame origin is
# no longer its camera): the shipped descriptor measured 1.44 deg / 0.057 m / IR 0.232 (geotransformer)
# and 0.85 deg / 0.024 m / IR 0.303 (redkitchen); the network alone (FPFH weight 0 under
# DBENET_TEST_MODEL_INDOOR) fails both (135-157 deg, IR 0.000).
INDOOR_RE_POSED_ROTVEC_DEG = (60.0, -90.0, 45.0)
INDOOR_RE_POSED_LIMITS = (5.0, 0.15, 0.12)  # rotation deg, translation m, inlier ratio floor


@pytest.mark.parametrize("name", ["geotransformer_demo", "redkitchen_5_to_0"])
def test_the_shipped_indoor_descriptor_registers_the_fragment_at_any_rotation(shared_data, one_torch_thread, name):
    from scipy.spatial.transform import Rotation

    from dbenet_core.io import read_points

    source = read_points(shared_data / PAIR_BY_NAME[name].source)[:, :3]
    T_moved = np.eye(4)
    T_moved[:3, :3] = Rotation.from_rotvec(INDOOR_RE_POSED_ROTVEC_DEG, degrees=True).as_matrix()
    T_moved[:3, 3] = source.mean(axis=0) - T_moved[:3, :3] @ source.mean(axis=0)
    assert_registers_re_posed(shared_data, name, T_moved, INDOOR_RE_POSED_LIMITS)


def test_shipped_outdoor_weights_match_hilti_keyframes_better_than_chance(figures):
    ratios = [figures(name).inlier_ratio for name in HILTI_PAIRS]
    assert np.mean(ratios) >= HILTI_MEAN_INLIER_RATIO_FLOOR, f"Hilti IR {np.round(ratios, 4).tolist()}"


@pytest.mark.xfail(strict=True, reason="the shipped outdoor model does not register these Hilti keyframes without "
                   "ICP yet; when one passes, measure the ceilings (scripts/measure_shipped_weights.py) and move "
                   "the pairs into LIMITS")
@pytest.mark.parametrize("name", HILTI_UNREGISTERED)
def test_shipped_outdoor_weights_register_hilti_keyframes(figures, name):
    got = figures(name)
    assert got.rotation_error_deg <= HILTI_SUCCESS[0] and got.translation_error_m <= HILTI_SUCCESS[1]


@pytest.mark.parametrize("name", ["indoor", "outdoor"])
def test_the_shipped_metadata_names_its_data_without_build_machine_paths(name):
    import json

    from dbenet_core.checkpoints import WEIGHTS_DIR

    def strings(value):
        if isinstance(value, dict):
            return [text for item in value.values() for text in strings(item)]
        if isinstance(value, list):
            return [text for item in value for text in strings(item)]
        return [value] if isinstance(value, str) else []

    provenance = json.loads((WEIGHTS_DIR / f"{name}.json").read_text())["provenance"]
    paths = [text for text in strings(provenance) if text.startswith(("/", "~")) or "\\" in text]
    assert not paths, f"{name}.json records paths of the machine that built it: {paths}"
