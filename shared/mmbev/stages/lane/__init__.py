"""The mandatory lane: the braking cone and the objects mandatory now, decoded from one sweep."""
