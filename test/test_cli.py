"""The ``dbenet`` command line: real pairs registered with FPFH, JSON output, exit codes, lazy subcommands."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dbenet_core.cli import main
from dbenet_core.geometry import transform_errors, transform_points
from dbenet_core.io import read_points, read_transform

REPOSITORY = Path(__file__).resolve().parents[1]

# (source, target, ground truth T_target_source, preset, max rotation error deg, max translation error m).
# The limits are 2-3x what FPFH reaches (2026-12-17, `dbenet register --descriptor fpfh --preset P`):
# geotransformer_demo 1.11 deg / 3.4 cm, redkitchen 2.76 deg / 5.7 cm (1.04 deg / 1.8 cm before the
# clouds were described about a grid-aligned centre, e455d05: RANSAC draws move it by 1-3 deg),
# KITTI 0.033 deg / 4.3 mm against the ICP reference.
REAL_PAIRS = {
    "geotransformer_demo": ("3dmatch/geotransformer_demo/src.npy", "3dmatch/geotransformer_demo/ref.npy",
                            "3dmatch/geotransformer_demo/gt.npy", "indoor", 3.0, 0.08),
    "redkitchen_5_to_0": ("3dmatch/redkitchen_0_5/cloud_bin_5.npy", "3dmatch/redkitchen_0_5/cloud_bin_0.npy",
                          "3dmatch/redkitchen_0_5/gt_T_5_to_0.txt", "indoor", 6.0, 0.12),
    "kitti_1_to_0": ("kitti/seq00_000000_000001/000001.bin", "kitti/seq00_000000_000001/000000.bin",
                     "kitti/seq00_000000_000001/T_velo1_to_velo0_icp.txt", "outdoor", 0.1, 0.012),
}


def run_json(capsys, argv: list[str]) -> tuple[int, dict]:
    code = main(argv + ["--json"])
    return code, json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("name", sorted(REAL_PAIRS))
def test_register_real_pairs_with_fpfh(shared_data, capsys, name):
    source, target, truth, preset, max_rotation, max_translation = REAL_PAIRS[name]
    code, result = run_json(
        capsys, ["register", str(shared_data / source), str(shared_data / target), "--descriptor", "fpfh", "--preset", preset]
    )
    rotation_error, translation_error = transform_errors(np.array(result["transformation"]), read_transform(shared_data / truth))
    assert code == 0 and result["accepted"] is True
    assert rotation_error < max_rotation and translation_error < max_translation
    assert result["num_inliers"] >= 30 and 0 < result["fitness"] <= 1 and result["inlier_rmse"] > 0
    assert result["timings"]["total"] > 0


def test_register_in_a_subprocess_writes_the_aligned_cloud(shared_data, tmp_path):
    source, target, truth, *_ = REAL_PAIRS["redkitchen_5_to_0"]
    aligned = tmp_path / "aligned.ply"
    completed = subprocess.run(
        [sys.executable, "-m", "dbenet_core.cli", "register", str(shared_data / source), str(shared_data / target),
         "--descriptor", "fpfh", "--refine", "--out", str(aligned)],
        cwd=REPOSITORY, capture_output=True, text=True, timeout=120,
    )
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.startswith("accepted\npreset indoor (auto: extent") and "T_target_source" in completed.stdout
    source_points = read_points(shared_data / source)
    written = read_points(aligned)
    expected = transform_points(source_points, read_transform(shared_data / truth))
    assert written.shape == source_points.shape
    assert np.median(np.linalg.norm(written - expected, axis=1)) < 0.1


@pytest.fixture
def good_cloud(tmp_path) -> Path:
    """A small structured cloud (points on three perpendicular planes), enough for FPFH and RANSAC."""
    rng = np.random.default_rng(0)
    planes = [np.column_stack([rng.random(800), rng.random(800), np.zeros(800)]),
              np.column_stack([rng.random(800), np.zeros(800), rng.random(800)]),
              np.column_stack([np.zeros(800), rng.random(800), rng.random(800)])]
    path = tmp_path / "good.npy"
    np.save(path, np.concatenate(planes).astype(np.float32))
    return path


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("missing.ply", None, "no such file"),
        ("empty.npy", np.zeros((0, 3), np.float32), "empty"),
        ("nan.npy", np.full((100, 3), np.nan, np.float32), "NaN or infinite"),
        ("two.npy", np.array([[0, 0, 0], [1, 1, 1]], np.float32), "RANSAC needs at least 3"),
        ("flat.npy", np.zeros(30, np.float32), "N x 3"),
        ("garbage.npy", b"this is not numpy", "not a readable .npy"),
        ("cloud.xyz", b"1 2 3\n", "unsupported"),
    ],
)
def test_unusable_input_exits_2_with_a_one_line_reason(tmp_path, capsys, good_cloud, name, content, message):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        np.save(path, content)
    assert main(["register", str(path), str(good_cloud), "--descriptor", "fpfh", "--voxel", "0.05", "--preset", "indoor"]) == 2
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1
    if name in ("missing.ply", "garbage.npy", "cloud.xyz"):
        assert str(path) in error, "a file that cannot be read is named"


def test_missing_network_checkpoint_exits_2(good_cloud, capsys):
    assert main(["register", str(good_cloud), str(good_cloud), "--descriptor", "dbenet", "--model", "/no/such/model.safetensors"]) == 2
    error = capsys.readouterr().err
    assert "/no/such/model.safetensors" in error and error.count("\n") == 1


def test_bad_option_exits_2(good_cloud, capsys):
    assert main(["register", str(good_cloud), str(good_cloud), "--voxel", "-1"]) == 2
    error = capsys.readouterr().err
    assert "positive" in error and "voxel" in error


def test_unrelated_clouds_are_rejected_with_exit_1(tmp_path, capsys, good_cloud):
    noise = tmp_path / "noise.npy"
    np.save(noise, np.random.default_rng(5).uniform(-5.0, 5.0, (3000, 3)).astype(np.float32))
    code, result = run_json(capsys, ["register", str(noise), str(good_cloud), "--descriptor", "fpfh", "--voxel", "0.05", "--preset", "indoor"])
    assert code == 1 and result["accepted"] is False and result["reason"].startswith(("gate", "matching"))


def test_training_subcommand_is_imported_only_when_chosen(monkeypatch, capsys, good_cloud):
    monkeypatch.setitem(sys.modules, "dbenet_core.training.cli", None)
    assert main(["register", str(good_cloud), str(good_cloud), "--descriptor", "fpfh", "--voxel", "0.05", "--preset", "indoor"]) == 0
    assert main(["train", "--help"]) == 2
    assert "dbenet train: unavailable" in capsys.readouterr().err


def test_cli_module_imports_no_training_synthetic_or_heavy_stack():
    check = (
        "import sys; from dbenet_core.cli import build_parser; build_parser(); "
        "loaded = [m for m in sys.modules if m.startswith(('dbenet_core.training', 'dbenet_core.synthetic', 'torch', 'open3d'))]; "
        "print(loaded)"
    )
    completed = subprocess.run([sys.executable, "-c", check], cwd=REPOSITORY, capture_output=True, text=True, timeout=60)
    assert completed.returncode == 0 and completed.stdout.strip() == "[]", completed.stdout + completed.stderr


def test_help_lists_every_subcommand(capsys):
    assert main(["--help"]) == 0
    usage = capsys.readouterr().out
    assert all(command in usage for command in ("register", "eval", "train", "synth"))


def test_the_yardstick_is_imported_only_when_eval_real_is_chosen():
    """`register` and `--help` do not pay for `eval real`'s yardstick (about 0.1 s of imports
    besides what `register` needs): the parser is built without it."""
    check = ("import sys; from dbenet_core.cli import build_parser; build_parser(); "
             "print([m for m in sys.modules if m.startswith(('dbenet_core.evaluation.yardstick', 'dbenet_core.evaluation.cli'))])")
    completed = subprocess.run([sys.executable, "-c", check], cwd=REPOSITORY, capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0 and completed.stdout.strip() == "[]", completed.stdout + completed.stderr


def test_eval_real_parses_its_options_when_chosen(capsys):
    """`eval real` is listed by `eval --help` and gets its own options (imported when chosen)."""
    assert main(["eval", "--help"]) == 0
    assert "real" in capsys.readouterr().out
    assert main(["eval", "real", "--help"]) == 0
    usage = capsys.readouterr().out
    assert usage.startswith("usage: dbenet eval real") and "--poses" in usage and "--groups" in usage
    assert main(["eval", "real", "--poses", "-1"]) == 2


@pytest.mark.parametrize("command", [["register", "a.ply", "b.ply"], ["eval", "3dmatch", "--root", "r"],
                                     ["eval", "kitti", "--root", "r"], ["eval", "pairs", "list.txt"]])
def test_options_left_out_keep_the_presets_values(command):
    """`dbenet eval 3dmatch` measures what `register` does: keypoints and seeds are the preset's."""
    from dbenet_core.cli import build_parser, config_from_args
    from dbenet_core.presets import preset

    for name in ("indoor", "outdoor"):
        assert config_from_args(build_parser().parse_args(command + ["--preset", name])) == preset(name)
    config = config_from_args(build_parser().parse_args(command + ["--preset", "indoor", "--keypoints", "0", "--seed", "4"]))
    assert config.match.num_keypoints is None and config.match.seed == config.ransac.seed == 4
    assert config.descriptor.fpfh_weight is None, "left out: the model's own FPFH weight"
    config = config_from_args(build_parser().parse_args(command + ["--preset", "outdoor", "--fpfh-weight", "0"]))
    assert config.descriptor.fpfh_weight == 0.0


def test_any_input_error_of_the_family_exits_2_with_one_line(good_cloud, capsys):
    """A configuration error (ConfigError, in no list of class names) is bad input too."""
    assert main(["register", str(good_cloud), str(good_cloud), "--descriptor", "fpfh", "--keypoints", "-5"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("dbenet: error: match.num_keypoints must be None or an integer of at least 1") and error.count("\n") == 1
    assert main(["register", str(good_cloud), str(good_cloud), "--fpfh-weight", "1.5"]) == 2
    assert "descriptor.fpfh_weight must be None or in [0, 1)" in capsys.readouterr().err


def test_register_chooses_the_preset_from_the_clouds_and_says_so(shared_data, capsys):
    """The default --preset auto: the KITTI pair gets the outdoor preset, printed and in --json."""
    source, target, truth, *_ = REAL_PAIRS["kitti_1_to_0"]
    code, result = run_json(capsys, ["register", str(shared_data / source), str(shared_data / target), "--descriptor", "fpfh"])
    assert code == 0 and result["preset"] == "outdoor" and result["preset_choice"]["extent"] > 50.0
    rotation_error, translation_error = transform_errors(np.array(result["transformation"]), read_transform(shared_data / truth))
    assert rotation_error < 1.0 and translation_error < 0.3
    assert main(["register", str(shared_data / source), str(shared_data / target), "--descriptor", "fpfh",
                 "--preset", "outdoor"]) == 0
    assert capsys.readouterr().out.startswith("accepted\npreset outdoor\nT_target_source")


def test_register_json_prints_only_json_on_stdout_when_open3d_warns(tmp_path, good_cloud):
    """Open3D's C++ log writes to file descriptor 1: with --json its warnings (here one from an
    empty KD-tree, during the registration and while writing --out) go to stderr, stdout parses whole."""
    script = (
        "import sys, open3d as o3d\n"
        "import dbenet_core.io as io, dbenet_core.registration as registration\n"
        "def warning_first(function):\n"
        "    def call(*args, **kwargs):\n"
        "        o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud())  # [Open3D WARNING] ... Failed due to no data.\n"
        "        print('a Python print')\n"
        "        return function(*args, **kwargs)\n"
        "    return call\n"
        "registration.register, io.write_points = warning_first(registration.register), warning_first(io.write_points)\n"
        "from dbenet_core.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    completed = subprocess.run(
        [sys.executable, "-c", script, "register", str(good_cloud), str(good_cloud), "--descriptor", "fpfh",
         "--voxel", "0.05", "--preset", "indoor", "--json", "--out", str(tmp_path / "aligned.ply")],
        cwd=REPOSITORY, capture_output=True, text=True, timeout=120,
    )
    assert completed.returncode == 0, completed.stderr
    assert json.loads(completed.stdout)["accepted"] is True, completed.stdout
    assert completed.stderr.count("Failed due to no data") == 2 and completed.stderr.count("a Python print") == 2
    assert (tmp_path / "aligned.ply").is_file()
