"""The demo's start: it runs the shipped weights or stops loudly, never a quiet fallback to FPFH."""

from __future__ import annotations

import shutil

import pytest

import dbenet_core.checkpoints as checkpoints
from dbenet_ros import demo


@pytest.fixture
def damaged_weights(tmp_path, monkeypatch):
    """A copy of the shipped weights folder whose outdoor .safetensors is cut in half."""
    folder = tmp_path / "weights"
    shutil.copytree(checkpoints.WEIGHTS_DIR, folder)
    weights = folder / "outdoor.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    monkeypatch.setattr(checkpoints, "WEIGHTS_DIR", folder)
    return weights


def test_demo_stops_with_a_reason_when_the_shipped_weights_are_unusable(damaged_weights, tmp_path, capsys):
    out = tmp_path / "demo"
    assert demo.main(["--out", str(out)]) == 1
    error = capsys.readouterr().err
    assert "shipped 'outdoor' DBENet weights are unusable" in error and str(damaged_weights) in error
    assert "--descriptor fpfh" in error
    assert not out.exists(), "the demo went on after finding the weights unusable"


def test_the_shipped_weights_load_for_the_demo():
    assert demo.weights_problem("dbenet", "outdoor") is None and demo.weights_problem("dbenet", "indoor") is None
    assert demo.weights_problem("fpfh", "outdoor") is None


def test_a_second_demo_run_replaces_the_first_runs_drive(tmp_path):
    from dbenet_core.synthetic import generate_drive

    first = demo.write_drive_bag(generate_drive(num_scans=3, seed=0), tmp_path)
    bag, stamps, poses = demo.write_drive_bag(generate_drive(num_scans=2, seed=1), tmp_path)
    assert bag == first[0] and len(stamps) == len(poses) == 2
    assert len(list((tmp_path / "kitti" / "sequences" / "00" / "velodyne").glob("*.bin"))) == 2
