"""nuScenes v1.0 dataset I/O: write a sensor-message stream as a dataset, replay a dataset as a stream."""
from .reader import DatasetError, NuScenesReader
from .writer import DEFAULT_VERSION, EVAL_SPLIT, ExportSummary, write_nuscenes

__all__ = ["DatasetError", "NuScenesReader", "DEFAULT_VERSION", "EVAL_SPLIT", "ExportSummary", "write_nuscenes"]
