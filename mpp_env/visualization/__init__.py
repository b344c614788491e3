"""Top-down rendering of scenes (pygame-ce, cached map backgrounds) and video/picture writing."""

from mpp_env.visualization.render import Renderer, default_renderer, log_replay_frames, render_frame
from mpp_env.visualization.video import VideoBackendError, mp4_available, save_picture, write_video
from mpp_env.visualization.viewer import Viewer

__all__ = [
    "Renderer",
    "VideoBackendError",
    "Viewer",
    "default_renderer",
    "log_replay_frames",
    "mp4_available",
    "render_frame",
    "save_picture",
    "write_video",
]
