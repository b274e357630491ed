"""The package's OpenMP wait policy: PASSIVE unless the user chose one (OMP_WAIT_POLICY or
GOMP_SPINCOUNT), set before torch loads so that libgomp reads it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
CHECK = ("import os, dbenet_core.features, torch; "
         "print(os.environ.get('OMP_WAIT_POLICY', 'unset'), 'torch' in __import__('sys').modules)")


def policy_seen(**variables: str) -> str:
    environment = {key: value for key, value in os.environ.items() if key not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    completed = subprocess.run([sys.executable, "-c", CHECK], cwd=REPOSITORY, env={**environment, **variables},
                               capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    policy, torch_loaded = completed.stdout.split()
    assert torch_loaded == "True"
    return policy


@pytest.mark.parametrize("variables, expected", [({}, "PASSIVE"), ({"OMP_WAIT_POLICY": "ACTIVE"}, "ACTIVE"),
                                                 ({"GOMP_SPINCOUNT": "10000"}, "unset")])
def test_the_wait_policy_is_passive_unless_the_user_chose_one(variables, expected):
    assert policy_seen(**variables) == expected
