"""Tracking a film into poses and keyframes (docs/method.md §Tracking).

Modules, in dependency order:

- :mod:`~diffffd._track.keys`: the fewest keyframes whose playback stays within a tolerance of
  a tracked pose per frame;
- :mod:`~diffffd._track.smooth`: the robust temporal smoothing of the trajectories;
- :mod:`~diffffd._track.hold`: how firmly the reference's texture pins each control point, and
  the continuation of the held points over the others (an occluder over a flat region);
- :mod:`~diffffd._track.core`: :class:`TrackSettings`, :class:`TrackResult` and
  :func:`track_frames`, which tracks frames given as arrays (reading film files is
  :mod:`diffffd._io.frames`' job; the public :func:`diffffd.track` that also takes a path
  lives in the command layer, :mod:`diffffd._commands.track`).
"""

from diffffd._track.core import TrackResult as TrackResult
from diffffd._track.core import TrackSettings as TrackSettings
from diffffd._track.core import track_frames as track_frames
from diffffd._track.keys import select_keys as select_keys

__all__ = ["TrackResult", "TrackSettings", "track_frames", "select_keys"]
