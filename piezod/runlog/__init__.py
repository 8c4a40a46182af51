"""Every run recorded to Rerun (one .rrd per run) and the run index."""
