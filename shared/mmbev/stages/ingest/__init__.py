"""Sources of sensor data: the synthetic world's cached export or a nuScenes folder."""
