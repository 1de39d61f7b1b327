"""The one parameter source: the schema (every default, bound and description), its versioned store, the
live view a running service reads each frame. May import mmbev.core only."""
