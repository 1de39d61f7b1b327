"""What each pipeline process runs, one folder per stage (ingest, sync, lidar, camera, fusion, lane): pure logic
over core types, the config and transport's pure contracts (the topic table, the wire messages, the per-frame
record); the services wire it to Zenoh (mmbev.transport.runtime is never imported here)."""
