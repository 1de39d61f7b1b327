"""Recordings: project messages as Foxglove messages (foxglove.py, pure), one MCAP file holding both those and every raw
message (mcap_writer.py), a live recorder on a running mesh (live.py), a nuScenes dataset as MCAP (dataset.py) and
a BEV picture of one recorded instant (render.py). Nothing here imports zenoh: live.py reaches the network through
mmbev.transport.runtime only."""
