"""The output writers (frames, videos, skip-pattern figures, trajectory plots, overlays) live in the
client's distribution, :mod:`disk_client.viz`, so that ``disk-client rollout`` writes the same
files as ``disk rollout`` without the server; re-exported here for the server's modules."""

from disk_client.viz import (frame_with_trajectory, plot_skip_pattern, plot_trajectory, save_frames_png, save_gif,
                             save_video, to_uint8, upscale)

__all__ = ["to_uint8", "upscale", "save_frames_png", "save_gif", "save_video", "plot_skip_pattern", "plot_trajectory",
           "frame_with_trajectory"]
