"""Write rendered frames as a video (.gif always; .mp4 with an ffmpeg backend) or a picture (.png).

GIFs use one palette taken from a few sample frames, so colours do not flicker and encoding
stays fast. MP4 needs `imageio-ffmpeg` (or PyAV); without either, `VideoBackendError` says so.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from PIL import Image

GIF_EXTENSIONS = (".gif",)
FFMPEG_EXTENSIONS = (".mp4", ".webm", ".mov", ".avi", ".mkv")
PICTURE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")
_PALETTE_SAMPLES = 4


class VideoBackendError(RuntimeError):
    """A video format that needs a backend (ffmpeg) that is not installed."""


def mp4_available() -> str | None:
    """The backend that writes .mp4 here (`imageio-ffmpeg` or `pyav`), or None."""
    if importlib.util.find_spec("imageio_ffmpeg") is not None:
        return "imageio-ffmpeg"
    if importlib.util.find_spec("av") is not None:
        return "pyav"
    return None


def _check_frame(frame: np.ndarray, where: str) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"{where}: expected an RGB frame [H, W, 3] uint8, got {frame.shape} {frame.dtype}")
    return frame


def save_picture(frame: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Save one RGB frame [H, W, 3] uint8 as a picture (format from the extension, e.g. .png)."""
    path = Path(path)
    if path.suffix.lower() not in PICTURE_EXTENSIONS:
        raise ValueError(f"{path}: picture extension must be one of {PICTURE_EXTENSIONS}")
    frame = _check_frame(frame, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(frame).save(path)
    return path


def write_video(frames: Iterable[np.ndarray], path: str | os.PathLike[str], fps: float = 10.0) -> Path:
    """Write RGB frames [H, W, 3] uint8 to `path`: .gif (PIL) or .mp4/.webm/... (ffmpeg backend)."""
    path = Path(path)
    ext = path.suffix.lower()
    if not fps > 0:
        raise ValueError(f"{path}: fps must be positive, got {fps}")
    if ext in GIF_EXTENSIONS:
        return _write_gif(frames, path, fps)
    if ext in FFMPEG_EXTENSIONS:
        return _write_ffmpeg(frames, path, fps)
    raise ValueError(f"{path}: video extension must be one of {GIF_EXTENSIONS + FFMPEG_EXTENSIONS}")


def _write_gif(frames: Iterable[np.ndarray], path: Path, fps: float) -> Path:
    arrays = [_check_frame(f, f"{path} frame {i}") for i, f in enumerate(frames)]
    if not arrays:
        raise ValueError(f"{path}: no frames to write")
    if len({a.shape for a in arrays}) > 1:
        raise ValueError(f"{path}: frames differ in size: {sorted({a.shape for a in arrays})}")
    picks = np.unique(np.linspace(0, len(arrays) - 1, _PALETTE_SAMPLES).round().astype(int))
    sample = Image.fromarray(np.concatenate([arrays[i] for i in picks], axis=0))
    palette = sample.quantize(colors=255, method=Image.Quantize.FASTOCTREE)
    images = [Image.fromarray(a).quantize(palette=palette, dither=Image.Dither.NONE) for a in arrays]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0, optimize=False
    )
    return path


def _write_ffmpeg(frames: Iterable[np.ndarray], path: Path, fps: float) -> Path:
    backend = mp4_available()
    if backend is None:
        raise VideoBackendError(
            f"{path}: writing {path.suffix} needs an ffmpeg backend: `pip install imageio-ffmpeg` "
            "(or `av`); or write a .gif instead"
        )
    import imageio.v2 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    if backend == "imageio-ffmpeg":
        # yuv420p plays everywhere and needs even sizes: macro_block_size 2 pads odd ones.
        writer = iio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                pixelformat="yuv420p", macro_block_size=2)
        with writer:
            count = 0
            for i, f in enumerate(frames):
                writer.append_data(_check_frame(f, f"{path} frame {i}"))
                count += 1
    else:
        import imageio.v3 as iio3

        arrays = [_check_frame(f, f"{path} frame {i}") for i, f in enumerate(frames)]
        count = len(arrays)
        if count:
            iio3.imwrite(path, np.stack(arrays), plugin="pyav", codec="libx264", fps=fps)
    if count == 0:
        path.unlink(missing_ok=True)
        raise ValueError(f"{path}: no frames to write")
    return path
