"""Everything around the numerical stages: config, I/O, catalog, stage graph, CLI, Dask."""
