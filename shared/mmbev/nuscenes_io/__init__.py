"""nuScenes v1.0 dataset I/O: write a sensor-message stream as a dataset, replay a dataset as a stream."""
from mmbev.nuscenes_io.reader import DatasetError, NuScenesReader
from mmbev.nuscenes_io.writer import DEFAULT_VERSION, EVAL_SPLIT, ExportSummary, write_nuscenes

__all__ = ["DatasetError", "NuScenesReader", "DEFAULT_VERSION", "EVAL_SPLIT", "ExportSummary", "write_nuscenes"]
