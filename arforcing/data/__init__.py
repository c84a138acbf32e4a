"""The data layer: GNM/NWM trajectory format, dataset registry, pose -> action conditioning,
image pipeline, dataset checks/splits (and, in samples.py / latent_cache.py, the sample builders
and the latent cache). See docs/data.md."""

from arforcing.data.format import (
    DataFormatError,
    DatasetPaths,
    EvalEntry,
    Trajectory,
    load_trajectory,
    read_eval_index,
    read_split,
    verify_jpeg,
    write_eval_index,
    write_split,
    write_trajectory,
)
from arforcing.data.registry import DatasetSpec, UnknownDatasetError, get_dataset, list_datasets, register_dataset
from arforcing.data.split import load_split_trajectories

__all__ = [
    "DataFormatError",
    "DatasetPaths",
    "DatasetSpec",
    "EvalEntry",
    "Trajectory",
    "UnknownDatasetError",
    "get_dataset",
    "list_datasets",
    "load_split_trajectories",
    "load_trajectory",
    "read_eval_index",
    "read_split",
    "register_dataset",
    "verify_jpeg",
    "write_eval_index",
    "write_split",
    "write_trajectory",
]
