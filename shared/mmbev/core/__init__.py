"""The shared vocabulary every other part may use: classes, sensor messages and the rig, geometry (frames,
ego motion), tokens, input health. Imports nothing else of mmbev."""
