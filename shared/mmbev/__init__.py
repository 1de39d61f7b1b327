"""mm-bev: real-time LiDAR + surround-camera BEV detection, computing where and when it matters.

The package is the library every service imports: contracts (classes, config schema), pure algorithms
(geometry, criticality, evaluation, the synthetic world, nuScenes-format I/O) and, later, the Zenoh runtime.
"""
__version__ = "0.1.0"
