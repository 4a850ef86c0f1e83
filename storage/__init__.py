"""Every byte on disk: scan files, MCAP archives, the results catalog, the model registry."""
