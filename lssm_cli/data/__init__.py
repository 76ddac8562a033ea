"""Datasets: the HDF5 episode store, multi-rate stacking, training windows and goal relabelling
(collecting episodes from an env is ``lssm_cli.run.collect``)."""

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
