"""MM-BEV's decisions: criticality, temporal ROIs, the budget planner and keyframes, and the coordinator
core that turns detections into the next frame's plan (and the plan's views for sync, encoders and fusion)."""
