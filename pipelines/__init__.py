"""Orchestration only: runs the per-scan library functions of cnmprep through dask (local or a cluster)."""
