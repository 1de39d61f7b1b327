"""The nuScenes taxonomy tables (category, attribute, visibility) with their official tokens.

The rows are schema constants of nuScenes v1.0 (the same in every release), kept in taxonomy.json next to this file
so the project never reads the shared data folder at run time.
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

TAXONOMY_FILE = Path(__file__).resolve().with_name("taxonomy.json")

# Visibility token by the visible fraction of the object: nuScenes bins v0-40, v40-60, v60-80, v80-100.
VISIBILITY_UPPER_BOUNDS = ((0.4, "1"), (0.6, "2"), (0.8, "3"), (float("inf"), "4"))
# The fraction a reader reports for a visibility token: the middle of its bin.
VISIBILITY_FRACTION = {"1": 0.2, "2": 0.5, "3": 0.7, "4": 0.9}


@lru_cache(maxsize=1)
def taxonomy() -> dict:
    """{'category': [...], 'attribute': [...], 'visibility': [...]} rows as nuScenes stores them."""
    data = json.loads(TAXONOMY_FILE.read_text())
    return {table: data[table] for table in ("category", "attribute", "visibility")}


def category_token(name: str) -> str:
    for row in taxonomy()["category"]:
        if row["name"] == name:
            return row["token"]
    raise ValueError(f"unknown nuScenes category {name!r}")


def attribute_token(name: str) -> str:
    for row in taxonomy()["attribute"]:
        if row["name"] == name:
            return row["token"]
    raise ValueError(f"unknown nuScenes attribute {name!r}")


def visibility_token(fraction: float) -> str:
    """The nuScenes visibility token ("1".."4") of a visible fraction in [0, 1]."""
    f = float(fraction)
    if not 0.0 <= f <= 1.0:
        raise ValueError(f"visibility fraction must lie in [0, 1], got {fraction!r}")
    for upper, token in VISIBILITY_UPPER_BOUNDS:
        if f < upper:
            return token
    return "4"
