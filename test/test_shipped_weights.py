"""The shipped DBENet weights (dbenet_core/model/weights) on real pairs: floors on the inlier ratio,
ceilings on the rotation / translation error, with each pair's preset and RANSAC only (no ICP).

The limits below were measured with ``scripts/measure_shipped_weights.py`` (2026-12-17 on 2 CPU cores,
seed 0) and set with a margin of 2-3x. Indoor: indoor.safetensors sha256 45fdc35e9580a088... of commit
9e6668e. Outdoor: 269e0fcf3dd7faee..., the fine-tuned model of 2026-12-17 (step 2300) (docs/MODELS.md); its
predecessor (3f13fb2b629958a9..., commit 2c57ac6) is in the "previous" column. When the weights
change, run that script, put the new figures here with the date and the commit, and say them in
the commit message. The figures each pair measured (IR, RE deg, TE m; untrained = a random-init
network of the same configuration, ``--untrained``):

    pair                  shipped                  previous outdoor         untrained
    geotransformer_demo   0.0509  1.33  0.021                               0.0155  18.6   0.84
    redkitchen_5_to_0     0.0499  2.40  0.052                               0.0110  17.3   1.33
    kitti_1_to_0          0.5181  0.397 0.045      0.4032  0.196 0.069      0.1285   4.02  0.97
    hilti_21_to_20        0.3069  1.13  0.116      0.0793  14.0  0.36       0.0573  14.0   0.36
    hilti_25_to_24        0.1619  1.04  0.227      0.0519  15.2  2.04       0.0447  15.2   2.04
    hilti_29_to_28        0.0886  20.0  1.55       0.0987  5.51  1.07       0.0324  20.0   2.13

(The indoor figures changed from 0.0505 / 3.96 / 0.019 and 0.0589 / 3.70 / 0.061 with the same
weights when clouds began to be described about a grid-aligned centre, commit e455d05.)

RANSAC seeds 1-4 gave 0.75-3.9 deg / 2-5 cm (geotransformer), 1.3-10.5 deg / 5-46 cm (redkitchen:
seeds 1 and 2 fail) and 0.09-0.31 deg / 3-13 cm (KITTI); the test uses the presets' seed 0.

Untrained weights fail every non-xfail limit test (IR 0.0155 / 0.0110 / 0.1285 / 0.0573 / 0.0447 / Hilti mean
0.045 under floors 0.025 / 0.029 / 0.26 / 0.15 / 0.08 / 0.09). Run another checkpoint under these tests the same way:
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
# The shipped outdoor model registers two of the three Hilti pairs without ICP (FPFH with the same
# settings reaches 0.74-0.91 deg / 11-14 cm on all three); its inlier ratio on them is well above
# an untrained network's (mean 0.186 against 0.045; the previous model's 0.077).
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

    def of(name: str):
        if name not in measured:
            measured[name] = measure(PAIR_BY_NAME[name], cache)
        return measured[name]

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
