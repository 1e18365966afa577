"""The matacq service: HTTP API, job runner on Dask, CLI and settings."""

__version__ = "0.1.0"
