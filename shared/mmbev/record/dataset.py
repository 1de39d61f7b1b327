"""A nuScenes-format dataset (real nuScenes or an `mmbev export`) as one MCAP recording, through the project's own
reader (mmbev.nuscenes_io.reader) and codecs: each sample_data becomes the message ingest would publish for it, and
the recorder writes it as a run's recording (raw channels and Foxglove channels alike), log time = sensor stamp.
So a user can look at their data in Foxglove, and a later replay reads the file as it reads a run."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

from mmbev.core.sensors import CameraFrame, EgoState, GroundTruth, LidarSweep, rig_to_dict
from mmbev.nuscenes_io.reader import NuScenesReader
from mmbev.record.mcap_writer import McapRecorder
from mmbev.transport import messages


def _topic_and_encoded(msg) -> Optional[tuple]:
    if isinstance(msg, LidarSweep):
        return f"sensor/lidar/{msg.channel}", messages.encode_lidar_sweep(msg)
    if isinstance(msg, CameraFrame):
        return f"sensor/camera/{msg.channel}", messages.encode_camera_frame(msg, "jpeg")
    if isinstance(msg, EgoState):
        return "sensor/ego", messages.encode_ego_state(msg)
    if isinstance(msg, GroundTruth):
        return "truth", messages.encode_ground_truth(msg)
    return None


def convert_dataset(dataroot: Union[str, Path], out: Union[str, Path], criticality_cfg,
                    scene: Optional[str] = None) -> dict:
    """Write the dataset's scenes (or one `scene`) into `out`; returns {"scenes", "messages" per MCAP topic, ...}."""
    from mmbev.transport import topics
    reader = NuScenesReader(dataroot)
    scenes = [scene] if scene else reader.scenes
    skipped = 0
    with McapRecorder(out, criticality_cfg) as rec:
        for name in scenes:
            calibrated = False
            for msg in reader.stream(name, decode_images=False):
                if not calibrated:  # each scene's rig first: the sensor frames of everything after it
                    rig = reader.rig_of(name)
                    calib = messages.encode_message(messages.Message(
                        "calibration", msg.stamp_ns, "ego", meta={"rig": rig_to_dict(rig)}))
                    rec.write("calibration", calib.header, calib.payload, msg.stamp_ns)
                    calibrated = True
                item = _topic_and_encoded(msg)
                if item is None or item[0] not in topics.TOPICS:  # a sensor the topic table has no topic for
                    skipped += 1
                    continue
                rec.write(item[0], item[1].header, item[1].payload, msg.stamp_ns)
    return {"dataset": str(dataroot), "out": str(out), "scenes": scenes, "bytes": Path(out).stat().st_size,
            "messages": dict(sorted(rec.counts.items())), "conversion_errors": dict(rec.errors),
            "skipped_sensors": skipped, "missing_files": reader.skipped_missing_files}
