"""Imaging pipeline: chip segmentation, robot detection, CSRT tracking, observations.

(The package-level name is ``segment_chip`` so that it does not shadow the
``microdreamer.vision.segment`` module.)

The bench's eyes, as in the paper's imaging pipeline and Algorithm 1. It depends on the
layout type and the processed-view renderer only, never on the simulator's physics.

- :func:`segment_chip` / :func:`segment_classical` / :func:`segment_sam`: chip image ->
  :class:`Segmentation` (free-space mask; ``.to_layout(um_per_px)``).
- :class:`Detector`: dark bubble cluster -> :class:`Detection` (centre, box, area).
- :class:`RobotTracker`: CSRT + detection checks + re-detection -> :class:`TrackResult`.
- :class:`Pipeline`: frame -> :class:`Observation` (processed 64x64 view, positions,
  size, status, timing), through a :class:`Calibration`.
"""

from microdreamer.vision.detect import Detection, Detector, DetectorConfig
from microdreamer.vision.pipeline import Calibration, Observation, Pipeline
from microdreamer.vision.segment import (
    AmbiguousChannelError,
    ChannelCandidate,
    Segmentation,
    SegmentationError,
    iou,
    segment_classical,
    segment_sam,
)
from microdreamer.vision.segment import segment as segment_chip
from microdreamer.vision.track import RobotTracker, Status, TrackResult, create_csrt

__all__ = [
    "AmbiguousChannelError", "Calibration", "ChannelCandidate", "Detection", "Detector",
    "DetectorConfig", "Observation", "Pipeline",
    "RobotTracker", "Segmentation", "SegmentationError", "Status", "TrackResult",
    "create_csrt", "iou", "segment_chip", "segment_classical", "segment_sam",
]
