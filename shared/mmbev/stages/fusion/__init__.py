"""Tracking of the fused detections (velocities from track history)."""
