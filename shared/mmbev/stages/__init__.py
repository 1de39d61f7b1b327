"""What each pipeline process runs, one folder per stage (ingest, sync, lidar, camera, fusion, lane): pure logic
over core types and the config; the services wire it to Zenoh. No transport here."""
