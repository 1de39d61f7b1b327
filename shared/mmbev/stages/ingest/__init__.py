"""Sources of sensor data (the synthetic world, streamed as it renders or replayed from its cache, or a nuScenes
folder) and the replay that plays them on the live timeline."""

from mmbev.stages.ingest.replay import Replay
from mmbev.stages.ingest.sources import Source, open_source

__all__ = ["Replay", "Source", "open_source"]
