"""Routing of keyword options to the typed option dataclasses of a generator."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from dbenet_core.synthetic.errors import SyntheticError


def split_options(options: dict[str, Any], *targets: type) -> list[dict[str, Any]]:
    """Split ``options`` by the field names of the dataclasses ``targets`` (first match wins).

    Raises :class:`SyntheticError` naming any key that belongs to none of them.
    """
    groups: list[dict[str, Any]] = [{} for _ in targets]
    names = [{f.name for f in dataclasses.fields(target)} for target in targets]
    unknown = []
    for key, value in options.items():
        index = next((i for i, fields in enumerate(names) if key in fields), None)
        if index is None:
            unknown.append(key)
        else:
            groups[index][key] = value
    if unknown:
        valid = sorted(set().union(*names))
        raise SyntheticError(f"unknown option(s) {sorted(unknown)}; expected some of {valid}")
    return groups


def seeded_generators(seed: int, count: int, stream: int = 0) -> list[np.random.Generator]:
    """``count`` independent random generators derived from a non-negative integer ``seed``;
    each ``stream`` (e.g. a scene index) gets its own, unaffected by how many streams are used."""
    root = np.random.SeedSequence(check_count("seed", seed, minimum=0), spawn_key=(stream,))
    return [np.random.default_rng(child) for child in root.spawn(count)]


def check_count(name: str, value: Any, minimum: int = 1) -> int:
    """``value`` as an int, or :class:`SyntheticError` when it is not an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise SyntheticError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)
