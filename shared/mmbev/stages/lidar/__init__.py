"""The classical LiDAR proposer (the learned LiDAR branch lives in mmbev.model)."""
