"""The sweep buffer, ego-motion compensation and camera bundling."""
