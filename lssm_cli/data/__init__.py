"""Datasets: the HDF5 episode store and episode collection."""

from lssm_cli.data.store import (
    FORMAT_NAME,
    FORMAT_VERSION,
    DatasetHeader,
    DatasetReader,
    DatasetWriter,
    Episode,
    load_episodes,
    read_header,
)

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "DatasetHeader",
    "DatasetReader",
    "DatasetWriter",
    "Episode",
    "load_episodes",
    "read_header",
]
