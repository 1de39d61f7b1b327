"""The fusion head's stage: step.py (one frame's features joined and decoded, tracked, published), decode.py (the
decode of one frame by its plan), tracking.py (tracks and their velocities)."""
