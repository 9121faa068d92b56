"""Reading and writing volumes: TIFF stacks and folders, multi-page TIFF with its voxel size, raw, npy, Zarr;
memory-mapped."""

from ._volume import (
    Volume,
    SliceStack,
    read_volume,
    write_volume,
    parse_voxel_size,
    volume_percentiles,
    TIFF_SUFFIXES,
    RAW_SUFFIXES,
    VOXEL_SIZE_HINT,
    open_tiff,
    tiff_errors,
    tiff_series,
    memory_limit_bytes,
    tiff_voxel_size,
)

__all__ = ["Volume", "SliceStack", "read_volume", "write_volume", "parse_voxel_size", "volume_percentiles",
           "TIFF_SUFFIXES", "RAW_SUFFIXES", "VOXEL_SIZE_HINT", "open_tiff", "tiff_errors", "tiff_series",
           "memory_limit_bytes", "tiff_voxel_size"]
