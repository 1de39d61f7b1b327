"""Scoring: nuScenes metrics and criticality-bucketed recall, live scoring of a running mesh, latency
breakdowns."""
