"""Every slice segmented: the plan (threshold, diameter, rings), blobs and their halos, sections that touch; instance
labels from tracks."""

from ._labels import (
    UNEXPLAINED,
    REACH,
    track_sections,
    slice_labels,
    iter_labels,
    write_labels,
    LABEL_FORMATS,
)
from ._slices import (
    NothingBrighter,
    SegmentationPlan,
    SliceBlobs,
    plan_segmentation,
    segment_slice,
    iter_segmented,
    ellipse_from_moments,
    pixel_covariance,
    default_workers,
    HALO_PX,
    denoise_slice,
    axes_of,
    robust_sigma,
)

__all__ = ["UNEXPLAINED", "REACH", "track_sections", "slice_labels", "iter_labels", "write_labels", "LABEL_FORMATS",
           "NothingBrighter", "SegmentationPlan", "SliceBlobs", "plan_segmentation", "segment_slice",
           "iter_segmented", "ellipse_from_moments", "pixel_covariance", "default_workers", "HALO_PX",
           "denoise_slice", "axes_of", "robust_sigma"]
