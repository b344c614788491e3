"""A pygame window that shows rendered frames: what an env's render_mode="human" needs."""

from __future__ import annotations

import os
import sys

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402


def _headless() -> bool:
    return sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class Viewer:
    """Shows frames [H, W, 3] uint8 in a window (SDL's dummy driver when there is no display)."""

    def __init__(self, caption: str = "mpp-env", fps: float | None = None):
        self.caption = caption
        self.fps = fps
        self._screen: pygame.Surface | None = None
        self._clock: pygame.time.Clock | None = None
        self.closed = False  # set when the user closes the window

    def show(self, frame: np.ndarray) -> None:
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"Viewer.show: expected an RGB frame [H, W, 3] uint8, got {frame.shape} {frame.dtype}")
        height, width = frame.shape[:2]
        if self._screen is None or self._screen.get_size() != (width, height):
            if _headless():
                os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
            pygame.display.init()
            pygame.display.set_caption(self.caption)
            self._screen = pygame.display.set_mode((width, height))
            self._clock = pygame.time.Clock()
        image = pygame.image.frombuffer(np.ascontiguousarray(frame).tobytes(), (width, height), "RGB")
        self._screen.blit(image, (0, 0))
        pygame.display.flip()
        for event in pygame.event.get():
            if event.type == pygame.QUIT:
                self.closed = True
        if self.fps and self._clock is not None:
            self._clock.tick(self.fps)

    def close(self) -> None:
        if self._screen is not None:
            pygame.display.quit()
            self._screen = None
