"""Deterministic nuScenes-style tokens (32 hex chars) from names, so a live run and an export of the same
scenario and seed agree on every sample token."""
from __future__ import annotations

import hashlib


def make_token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def scene_name(scenario: str, seed: int) -> str:
    return f"{scenario}-{seed}"


def sample_token(scene: str, index: int) -> str:
    return make_token(scene, "sample", index)
