"""The layers of the house (setup.cfg's [importlinter] contracts) hold: msg_tools independent of
the pipeline, dbenet_core's modules from geometry and configuration up to the command lines, the
ROS package on top, and no cycle between sibling modules. ``lint-imports`` is a development tool
(requirements-dev.txt): without it the test is skipped."""

from __future__ import annotations

import configparser
import subprocess
import sys
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def test_the_import_contracts_of_setup_cfg_are_kept():
    if not LINT_IMPORTS.is_file():
        pytest.skip(f"import-linter is not installed ({LINT_IMPORTS} missing): "
                    "pip install -r requirements-dev.txt to check the layer contracts")
    checked = subprocess.run([str(LINT_IMPORTS), "--no-cache", "--no-logo", "setup.cfg"], cwd=REPOSITORY,
                             capture_output=True, text=True, timeout=300)
    assert checked.returncode == 0, f"lint-imports found a broken contract:\n{checked.stdout}\n{checked.stderr}"
    setup = configparser.ConfigParser()
    setup.read(REPOSITORY / "setup.cfg")
    contracts = [section for section in setup.sections() if section.startswith("importlinter:contract:")]
    assert contracts, "setup.cfg declares no import contract"
    assert f"Contracts: {len(contracts)} kept, 0 broken." in checked.stdout, checked.stdout
