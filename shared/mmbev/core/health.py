"""Health that flows downstream (openpilot's `valid = sm.all_checks()` on every output): each stage stamps what it
publishes with whether everything that output was computed from was there and valid, and says why not.

    health = InputHealth("fusion_head")
    health.upstream(lf.valid, lf.meta)                        # the input's own flag and reasons, carried on
    health.require(fused or not planned, "no camera features within 0.25 s (LiDAR-only)")
    out.put(Detections(..., meta=health.stamp(meta), valid=health.valid))

The message header's `ok` flag is `valid`; the record says `inputs_valid` and, when false, `invalid_inputs`: the
reasons, each named by the stage that found it ("sync: no frame from CAM_BACK within 0.09 s"), carried unchanged
through every later stage, so the planner at the end of the chain reads the root cause. Pure: no transport.
"""
from __future__ import annotations

from typing import Mapping, Optional

MAX_REASONS = 8


class InputHealth:
    """The health of one output's inputs, built while the stage computes it."""

    def __init__(self, service: str):
        self.service = service
        self.reasons: list = []

    def _add(self, reason: str) -> None:
        if reason not in self.reasons and len(self.reasons) < MAX_REASONS:
            self.reasons.append(reason)

    def require(self, ok: bool, reason: str) -> bool:
        """A check this stage makes on its own inputs; a failed one is recorded as '<service>: <reason>'."""
        if not ok:
            self._add(f"{self.service}: {reason}")
        return bool(ok)

    def upstream(self, valid: bool, meta: Optional[Mapping] = None, source: str = "") -> bool:
        """An input message's validity flag; its reasons (meta['invalid_inputs']) are carried on unchanged."""
        if valid:
            return True
        reasons = (meta or {}).get("invalid_inputs") if isinstance(meta, Mapping) else None
        if isinstance(reasons, (list, tuple)) and reasons:
            for r in reasons:
                self._add(str(r))
        else:
            self._add(f"{self.service}: {source or 'an input'} was marked invalid upstream")
        return False

    @property
    def valid(self) -> bool:
        return not self.reasons

    def stamp(self, meta: dict) -> dict:
        """meta with inputs_valid (and invalid_inputs when false); returns meta."""
        meta["inputs_valid"] = self.valid
        if self.reasons:
            meta["invalid_inputs"] = list(self.reasons)
        else:
            meta.pop("invalid_inputs", None)
        return meta

    def summary(self) -> str:
        return "; ".join(self.reasons) if self.reasons else "all inputs valid"
