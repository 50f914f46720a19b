"""lbdsil command line."""
