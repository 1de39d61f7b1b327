"""The classical camera branch: inverse perspective mapping onto the BEV grid."""
