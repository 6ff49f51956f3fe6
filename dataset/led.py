"""Find the sync LED in a video and time its on and off edges to a fraction of a frame.

Two layers:

- Pure functions on a per-frame brightness trace: :func:`find_led_edges` checks that the trace
  steps up exactly once (and down at most once) and times each edge from the partially
  exposed frame, :func:`subframe_on_time` / :func:`subframe_off_time` do the sub-frame maths.
- :func:`scan_video` reads the video once, sequentially, trusting ``CAP_PROP_POS_MSEC`` for
  each frame's time. Without an ROI it looks for the LED on a coarse grid of block means of
  the green channel (:class:`LedFinder`); once one small region has stepped up sharply and
  stayed up, only that region is read from every later frame.

Sub-frame timing. Frame ``j`` integrates light over its exposure window
``[t_j, t_j + E]`` (``t_j`` = the frame's presentation time = exposure start, ``E`` = exposure
time, ``E <= T`` the frame period). With the trace normalised between the local off and on
levels, a frame's value ``p_j`` is the lit fraction of its exposure. For an on edge at
``t_on``: ``p_j = clip(t_j + E - t_on, 0, E) / E``; for an off edge at ``t_off``:
``p_j = clip(t_off - t_j, 0, E) / E``. With ``k`` the first frame past half-way, only frames
``k - 1`` and ``k`` can be partial, and ``S = p_{k-1} + p_k`` gives the switch time in closed
form (see the two functions). When ``E < T`` and ``S`` is within noise of 1, the switch fell
in the unexposed gap between frames and the middle of the gap is returned.
Brightness is taken as linear in the pixel values (mean over the region).

The code lives in four modules, all re-exported here: :mod:`dataset.led_edges` (the trace
maths), :mod:`dataset.led_finder` (the region search), :mod:`dataset.led_scan` (the video pass)
and :mod:`dataset.led_marks` (the coded sync's marks).
"""

from __future__ import annotations

from dataset.led_edges import (
    LUMA_BGR,
    ROI_HINT,
    LedEdge,
    LedEdges,
    Roi,
    find_led_edges,
    subframe_off_time,
    subframe_on_time,
)
from dataset.led_finder import DIP_MARGIN, DIP_WINDOW, FinderConfig, LedFinder
from dataset.led_marks import EDGE_SIGMA_FLOOR_S, MAX_MARK_S, CodedMarks, TimedEdge, find_led_marks
from dataset.led_scan import (
    SATURATION_LEVEL,
    VideoScan,
    _box_from_finder,
    open_video,
    roi_luma,
    scan_video,
    select_blocks,
)

__all__ = [
    "DIP_MARGIN",
    "DIP_WINDOW",
    "EDGE_SIGMA_FLOOR_S",
    "LUMA_BGR",
    "MAX_MARK_S",
    "ROI_HINT",
    "SATURATION_LEVEL",
    "CodedMarks",
    "FinderConfig",
    "LedEdge",
    "LedEdges",
    "LedFinder",
    "Roi",
    "TimedEdge",
    "VideoScan",
    "_box_from_finder",
    "find_led_edges",
    "find_led_marks",
    "open_video",
    "roi_luma",
    "scan_video",
    "select_blocks",
    "subframe_off_time",
    "subframe_on_time",
]
