"""Fast top-down rendering of a scene: cached map background, agents as oriented boxes, GMM forecasts.

pygame-ce surfaces do the drawing (measured 2.6 ms a busy 512x512 frame against 5.8 ms for
PIL.ImageDraw); the static map of a scene is drawn once per scale into a cached background and
each frame blits the window it needs. Geometry is computed with numpy for all shapes at once;
only the draw calls (one per shape) run in Python.
"""

from __future__ import annotations

import colorsys
import hashlib
import os
import sys
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

# Drawing on Surfaces needs no video driver, so none is chosen here (the human-mode Viewer picks one).
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402

from mpp_env.data.enums import ObjectType, PolylineType, SignalState  # noqa: E402
from mpp_env.data.scenario import Scenario  # noqa: E402

# ---- palette -------------------------------------------------------------------------------
BACKGROUND = (74, 78, 86)
DRIVABLE_AREA = (92, 96, 105)
LANE_CENTER = (132, 138, 150)
WHITE_LINE = (236, 236, 236)
YELLOW_LINE = (240, 196, 40)
VIRTUAL_LINE = (110, 115, 125)
ROAD_EDGE = (22, 22, 26)
STOP_LINE = (250, 250, 250)
STOP_SIGN = (210, 30, 30)
POLYGON_FILL = {  # translucent fills of closed polygons
    PolylineType.CROSSWALK: (255, 255, 255, 70),
    PolylineType.SPEED_BUMP: (240, 196, 40, 80),
    PolylineType.DRIVEWAY: (160, 160, 170, 60),
}
CONTROLLED = (232, 56, 56)  # the policy's agents
SIMULATED = (250, 176, 40)  # sim agents (IDM, constant velocity, predictor-driven)
LOGGED = (188, 200, 218)  # agents replayed from the log
OUTLINE = (16, 16, 20)
ROUTE = (255, 110, 140, 95)
SIGNAL_COLOURS = {
    SignalState.UNKNOWN: (150, 150, 150),
    SignalState.ARROW_STOP: (230, 30, 30),
    SignalState.STOP: (230, 30, 30),
    SignalState.FLASHING_STOP: (230, 30, 30),
    SignalState.ARROW_CAUTION: (245, 200, 30),
    SignalState.CAUTION: (245, 200, 30),
    SignalState.FLASHING_CAUTION: (245, 200, 30),
    SignalState.ARROW_GO: (40, 210, 80),
    SignalState.GO: (40, 210, 80),
}
# Forecast hue by time along the horizon: green (now) -> cyan -> blue -> magenta (horizon end).
FORECAST_HUES = (0.33, 0.85)
_TIME_LUT = np.array(
    [colorsys.hsv_to_rgb(h, 0.85, 1.0) for h in np.linspace(*FORECAST_HUES, 256)], np.float64
)
TIME_LUT = (_TIME_LUT * 255).round().astype(np.uint8)  # [256, 3]

# Default box sizes (length, width) by ObjectType where a track has no size.
_DEFAULT_SIZE = np.array([[4.5, 2.0], [4.5, 2.0], [0.8, 0.8], [2.0, 0.8], [1.0, 1.0]], np.float32)

MAX_BACKGROUND_PIXELS = 12_000_000  # ~48 MB of 32-bit surface per cached scene scale
MAX_CACHED_PIXELS = 32_000_000  # all cached backgrounds together (~128 MB)
_FORECAST_COLOUR_CHUNKS = 10  # the horizon is drawn in this many hue bands
_ELLIPSE_POINTS = 12
_ELLIPSES_PER_MODE = 8


@dataclass
class Background:
    """The static map of one scene drawn once: `surface` covers world x >= left, y <= top at `ppm`."""

    surface: pygame.Surface
    left: float
    top: float
    ppm: float
    key: tuple[Any, ...]

    @property
    def world_size(self) -> tuple[float, float]:
        return self.surface.get_width() / self.ppm, self.surface.get_height() / self.ppm


class Renderer:
    """Renders frames of scenarios; keeps the last few map backgrounds (LRU) so a replay draws the map once."""

    def __init__(self, max_cached: int = 8):
        self.max_cached = max_cached
        self._cache: OrderedDict[tuple[Any, ...], Background] = OrderedDict()
        self.hits = 0
        self.misses = 0
        self._overlays: dict[tuple[int, int], pygame.Surface] = {}

    # ---- cache ---------------------------------------------------------------------------
    def cache_info(self) -> dict[str, int]:
        """Background cache statistics: hits, misses, cached backgrounds."""
        return {"hits": self.hits, "misses": self.misses, "size": len(self._cache)}

    def clear_cache(self) -> None:
        self._cache.clear()

    def background(self, scenario: Scenario, ppm: float, margin_m: float) -> Background:
        """The cached map background of `scenario` at `ppm` pixels per metre (drawn on first use)."""
        key = (_scenario_key(scenario), round(float(ppm), 6), round(float(margin_m), 3))
        bg = self._cache.get(key)
        if bg is not None:
            self.hits += 1
            self._cache.move_to_end(key)
            return bg
        self.misses += 1
        bg = _draw_background(scenario, ppm, margin_m, key)
        self._cache[key] = bg
        total = sum(b.surface.get_width() * b.surface.get_height() for b in self._cache.values())
        while len(self._cache) > 1 and (len(self._cache) > self.max_cached or total > MAX_CACHED_PIXELS):
            _, old = self._cache.popitem(last=False)
            total -= old.surface.get_width() * old.surface.get_height()
        return bg

    # ---- frames --------------------------------------------------------------------------
    def render(
        self,
        scenario: Scenario,
        step: int,
        *,
        xy: np.ndarray | None = None,
        heading: np.ndarray | None = None,
        valid: np.ndarray | None = None,
        controlled: np.ndarray | None = None,
        simulated: np.ndarray | None = None,
        forecasts: dict[str, np.ndarray] | None = None,
        route: np.ndarray | None = None,
        center: np.ndarray | None = None,
        view_size_m: float = 80.0,
        width: int = 512,
        height: int = 512,
        show_covariance: bool = False,
    ) -> np.ndarray:
        """One top-down RGB frame [height, width, 3] uint8 of `scenario` at `step`; see `render_frame`."""
        n, t = scenario.num_tracks, scenario.num_steps
        if not 0 <= step < t:
            raise ValueError(f"scenario {scenario.scenario_id!r}: step {step} outside [0, {t})")
        if width < 1 or height < 1 or not view_size_m > 0:
            raise ValueError(f"render: width {width}, height {height}, view_size_m {view_size_m} must be positive")
        log_xy, log_heading, log_valid = scenario.xy[:, step], scenario.heading[:, step], scenario.valid[:, step]
        xy = log_xy if xy is None else _check_shape("xy", xy, (n, 2), np.float64)
        heading = log_heading if heading is None else _check_shape("heading", heading, (n,), np.float64)
        valid = log_valid if valid is None else _check_shape("valid", valid, (n,), bool)
        controlled = _agent_mask("controlled", controlled, n)
        if simulated is None:
            # Agents off their logged state are sim-driven (IDM, constant velocity, predictor).
            moved = np.linalg.norm(np.asarray(xy, np.float64) - log_xy, axis=-1) > 0.05
            simulated = valid & ~controlled & (moved | ~log_valid)
        else:
            simulated = _agent_mask("simulated", simulated, n) & ~controlled
        valid = valid & np.isfinite(xy).all(-1) & np.isfinite(heading)

        ppm = width / float(view_size_m)
        cx, cy = _view_center(scenario, step, xy, valid, controlled, center)
        margin_m = 0.5 * max(width, height) / ppm
        bg = self.background(scenario, ppm, margin_m)

        # A 32-bit frame: alpha blits onto it are ~6x faster than onto a 24-bit one over a numpy buffer.
        frame = pygame.Surface((width, height))
        left, top = _blit_background(frame, bg, cx, cy, ppm)

        def to_px(p: np.ndarray) -> np.ndarray:
            p = np.asarray(p, np.float64)
            return np.stack([(p[..., 0] - left) * ppm, (top - p[..., 1]) * ppm], -1)

        _draw_signals(frame, scenario, step, to_px, ppm)
        if route is not None or forecasts is not None:
            overlay = self._overlay(width, height)
            if route is not None:
                _draw_route(overlay, _check_route(route), to_px, ppm)
            if forecasts is not None:
                _draw_forecasts(overlay, forecasts, to_px, ppm, show_covariance)
            frame.blit(overlay, (0, 0))
        size = _agent_sizes(scenario, step)
        _draw_agents(frame, to_px(xy), np.asarray(heading, np.float64), size * ppm, valid, controlled, simulated)
        return _to_array(frame)

    def _overlay(self, width: int, height: int) -> pygame.Surface:
        overlay = self._overlays.get((width, height))
        if overlay is None:
            overlay = self._overlays[(width, height)] = pygame.Surface((width, height), pygame.SRCALPHA)
        overlay.fill((0, 0, 0, 0))
        return overlay


_DEFAULT_RENDERER = Renderer()


def default_renderer() -> Renderer:
    """The module's shared Renderer (and its background cache) behind `render_frame`."""
    return _DEFAULT_RENDERER


def render_frame(
    scenario: Scenario,
    step: int,
    *,
    xy: np.ndarray | None = None,
    heading: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    controlled: np.ndarray | None = None,
    simulated: np.ndarray | None = None,
    forecasts: dict[str, np.ndarray] | None = None,
    route: np.ndarray | None = None,
    center: np.ndarray | None = None,
    view_size_m: float = 80.0,
    width: int = 512,
    height: int = 512,
    show_covariance: bool = False,
) -> np.ndarray:
    """Top-down RGB frame [height, width, 3] uint8 of `scenario` at `step`, north (+y) up.

    `xy [N,2]`, `heading [N]`, `valid [N]` replace the logged state at `step` (the simulated
    state); `controlled [N]` (mask or indices) marks the policy's agents (red), `simulated [N]`
    the sim agents (amber; default: agents away from their logged position), the rest are log
    replay (light blue-grey). `forecasts` = {`means [K,M,H,2]`, `probs [K,M]`, optional
    `covariances [K,M,H,2,2]` or `[K,M,H,3]` (sigma_x, sigma_y, rho), optional `mask [K]`} in the
    scene frame: hue by time along the horizon, opacity by mode probability, 1-sigma ellipses
    with `show_covariance`. `route [R,2]` is drawn as a translucent band. `center` (default: the
    first controlled agent, else the sdc) is the view centre; `view_size_m` the view's width.
    """
    return _DEFAULT_RENDERER.render(
        scenario,
        step,
        xy=xy,
        heading=heading,
        valid=valid,
        controlled=controlled,
        simulated=simulated,
        forecasts=forecasts,
        route=route,
        center=center,
        view_size_m=view_size_m,
        width=width,
        height=height,
        show_covariance=show_covariance,
    )


def log_replay_frames(
    scenario: Scenario,
    *,
    steps: range | None = None,
    width: int = 512,
    height: int = 512,
    view_size_m: float = 80.0,
    renderer: Renderer | None = None,
) -> Iterator[np.ndarray]:
    """Frames of the logged scenario, following the sdc (drawn as the controlled agent) with its
    logged path ahead as the route."""
    renderer = renderer or _DEFAULT_RENDERER
    sdc = scenario.sdc_index
    controlled = np.zeros(scenario.num_tracks, bool)
    if 0 <= sdc < scenario.num_tracks:
        controlled[sdc] = True
    for step in steps if steps is not None else range(scenario.num_steps):
        route = None
        if controlled.any():
            ahead = scenario.valid[sdc, step:]
            route = scenario.xy[sdc, step:][ahead] if ahead.sum() >= 2 else None
        yield renderer.render(scenario, step, controlled=controlled, route=route, width=width, height=height,
                              view_size_m=view_size_m)


# ---- input checks ------------------------------------------------------------------------------
def _check_shape(name: str, arr: np.ndarray, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape != shape:
        raise ValueError(f"render: {name} has shape {arr.shape}, expected {shape}")
    return arr.astype(dtype, copy=False)


def _agent_mask(name: str, mask: np.ndarray | None, n: int) -> np.ndarray:
    """A bool mask [n] from None, a bool mask or agent indices."""
    if mask is None:
        return np.zeros(n, bool)
    mask = np.asarray(mask)
    if mask.dtype == bool:
        return _check_shape(name, mask, (n,), bool)
    if mask.ndim > 1 or (mask.size and (mask.min() < 0 or mask.max() >= n)):
        raise ValueError(f"render: {name} indices {mask.tolist()} must be a 1-D list within [0, {n})")
    out = np.zeros(n, bool)
    out[mask.astype(np.int64)] = True
    return out


def _check_route(route: np.ndarray) -> np.ndarray:
    route = np.asarray(route, np.float64)
    if route.ndim != 2 or route.shape[1] < 2:
        raise ValueError(f"render: route has shape {route.shape}, expected [R, 2]")
    return route[np.isfinite(route[:, :2]).all(-1), :2]


def _scenario_key(scenario: Scenario) -> tuple[Any, ...]:
    """Identifies a scene's map by content (store reads give new arrays for the same scene)."""
    pts = scenario.points
    sample = pts[:: max(1, len(pts) // 256)].tobytes() + scenario.polyline_type.tobytes()
    digest = hashlib.blake2b(sample, digest_size=12).hexdigest()
    return (scenario.scenario_id, len(pts), scenario.num_polylines, digest)


# ---- view ------------------------------------------------------------------------------------
def _view_center(
    scenario: Scenario, step: int, xy: np.ndarray, valid: np.ndarray, controlled: np.ndarray, center: Any
) -> tuple[float, float]:
    if center is not None:
        c = np.asarray(center, np.float64).reshape(-1)
        if c.shape[0] < 2 or not np.isfinite(c[:2]).all():
            raise ValueError(f"render: center {center!r} must be a finite (x, y)")
        return float(c[0]), float(c[1])
    candidates = np.flatnonzero(controlled & valid)
    if candidates.size:
        return tuple(float(v) for v in xy[candidates[0]])
    sdc = scenario.sdc_index
    if 0 <= sdc < len(valid) and valid[sdc]:
        return tuple(float(v) for v in xy[sdc])
    if valid.any():
        return tuple(float(v) for v in np.asarray(xy, np.float64)[valid].mean(0))
    if scenario.num_map_points:
        return tuple(float(v) for v in scenario.points[:, :2].astype(np.float64).mean(0))
    return 0.0, 0.0


def _blit_background(frame: pygame.Surface, bg: Background, cx: float, cy: float, ppm: float) -> tuple[float, float]:
    """Blit the window of `bg` centred on (cx, cy); returns the frame's world (left, top)."""
    width, height = frame.get_size()
    frame.fill(BACKGROUND)
    scale = bg.ppm / ppm
    # Integer crop origin in background pixels; the frame's transform follows it exactly.
    u0 = int(round((cx - bg.left) * bg.ppm - 0.5 * width * scale))
    v0 = int(round((bg.top - cy) * bg.ppm - 0.5 * height * scale))
    left, top = bg.left + u0 / bg.ppm, bg.top - v0 / bg.ppm
    crop = pygame.Rect(u0, v0, int(round(width * scale)), int(round(height * scale)))
    src = crop.clip(bg.surface.get_rect())
    if src.width <= 0 or src.height <= 0:
        return left, top
    if scale == 1.0:
        frame.blit(bg.surface, (src.x - u0, src.y - v0), src)
    else:  # the background was drawn at a lower scale to fit the pixel budget
        part = pygame.transform.scale(
            bg.surface.subsurface(src), (max(1, round(src.width / scale)), max(1, round(src.height / scale)))
        )
        frame.blit(part, (round((src.x - u0) / scale), round((src.y - v0) / scale)))
    return left, top


def _to_array(frame: pygame.Surface) -> np.ndarray:
    """The frame as a fresh [H, W, 3] uint8 array: a channel-by-channel copy out of the 32-bit pixels,
    about 4x faster than transposing `surfarray.pixels3d`."""
    width, height = frame.get_size()
    shifts = frame.get_shifts()[:3]
    if frame.get_bytesize() != 4 or sys.byteorder != "little" or any(sh % 8 for sh in shifts):
        return np.frombuffer(bytearray(pygame.image.tobytes(frame, "RGB")), np.uint8).reshape(height, width, 3)
    view = pygame.surfarray.pixels2d(frame)  # [W, H] uint32 view; locks the surface until deleted
    raw = np.ascontiguousarray(view.T).view(np.uint8).reshape(height, width, 4)
    del view
    out = np.empty((height, width, 3), np.uint8)
    for channel, shift in enumerate(shifts):
        out[..., channel] = raw[..., shift // 8]
    return out


# ---- static map --------------------------------------------------------------------------------
def _background_extent(scenario: Scenario, margin_m: float, ppm: float) -> tuple[float, float, float, float]:
    """World box (xmin, ymin, xmax, ymax) to draw: map and agents padded by half a view; around the
    agents only when the whole map would exceed the pixel budget."""
    agents = scenario.xy[scenario.valid].astype(np.float64)
    boxes = [(p.min(0), p.max(0)) for p in (scenario.points[:, :2].astype(np.float64), agents) if len(p)]
    if not boxes:
        return -margin_m, -margin_m, margin_m, margin_m
    lo = np.min([b[0] for b in boxes], 0) - margin_m
    hi = np.max([b[1] for b in boxes], 0) + margin_m
    if len(agents) and np.prod(hi - lo) * ppm * ppm > MAX_BACKGROUND_PIXELS:
        lo = np.maximum(lo, agents.min(0) - 2 * margin_m)
        hi = np.minimum(hi, agents.max(0) + 2 * margin_m)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _draw_background(scenario: Scenario, ppm: float, margin_m: float, key: tuple[Any, ...]) -> Background:
    """Draw the map once, supersampled 2x when the pixel budget allows (antialiased by the downscale)."""
    xmin, ymin, xmax, ymax = _background_extent(scenario, margin_m, ppm)
    area_px = (xmax - xmin) * (ymax - ymin) * ppm * ppm
    bg_ppm = ppm if area_px <= MAX_BACKGROUND_PIXELS else ppm * np.sqrt(MAX_BACKGROUND_PIXELS / area_px)
    supersample = 2 if area_px * 4 <= MAX_BACKGROUND_PIXELS else 1
    draw_ppm = bg_ppm * supersample
    size = (max(1, int(np.ceil((xmax - xmin) * bg_ppm))), max(1, int(np.ceil((ymax - ymin) * bg_ppm))))
    surface = pygame.Surface((size[0] * supersample, size[1] * supersample))
    surface.fill(BACKGROUND)
    if scenario.num_polylines:
        _draw_map(surface, scenario, xmin, ymax, draw_ppm)
    if supersample > 1:
        surface = pygame.transform.smoothscale(surface, size)
    return Background(surface=surface, left=xmin, top=ymax, ppm=float(bg_ppm), key=key)


def _draw_map(surface: pygame.Surface, scenario: Scenario, left: float, top: float, ppm: float) -> None:
    """Polygons, lane centres, road lines, road edges, stop lines and signs, in that order."""
    px = np.stack(
        [(scenario.points[:, 0] - left) * ppm, (top - scenario.points[:, 1]) * ppm], -1
    ).astype(np.float64)
    types = scenario.polyline_type.astype(np.int64)
    starts, lengths = scenario.polyline_start.astype(np.int64), scenario.polyline_length.astype(np.int64)

    def select(*wanted: PolylineType) -> np.ndarray:
        return np.flatnonzero(np.isin(types, [int(w) for w in wanted]))

    def width_px(metres: float, minimum: int = 1) -> int:
        return max(minimum, int(round(metres * ppm)))

    # Drivable area opaque, the other polygons translucent on one alpha layer.
    for i in select(PolylineType.DRIVABLE_AREA):
        _polygon(surface, DRIVABLE_AREA, px[starts[i] : starts[i] + lengths[i]])
    fills = select(*POLYGON_FILL)
    if fills.size:
        layer = pygame.Surface(surface.get_size(), pygame.SRCALPHA)
        for i in fills:
            _polygon(layer, POLYGON_FILL[PolylineType(types[i])], px[starts[i] : starts[i] + lengths[i]])
        surface.blit(layer, (0, 0))

    lanes = select(PolylineType.LANE_UNDEFINED, PolylineType.LANE_FREEWAY, PolylineType.LANE_SURFACE_STREET,
                   PolylineType.LANE_BIKE)
    _dashed(surface, LANE_CENTER, px, starts[lanes], lengths[lanes], width_px(0.12), 2.0 * ppm, 3.0 * ppm)
    _dashed(surface, VIRTUAL_LINE, px, *_pick(select(PolylineType.ROAD_LINE_VIRTUAL), starts, lengths),
            width_px(0.1), 0.8 * ppm, 2.0 * ppm)

    line = width_px(0.15)
    white_broken = select(PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE, PolylineType.ROAD_LINE_UNKNOWN)
    yellow_broken = select(PolylineType.ROAD_LINE_BROKEN_SINGLE_YELLOW, PolylineType.ROAD_LINE_BROKEN_DOUBLE_YELLOW)
    _dashed(surface, WHITE_LINE, px, *_pick(white_broken, starts, lengths), line, 3.0 * ppm, 9.0 * ppm)
    _dashed(surface, YELLOW_LINE, px, *_pick(yellow_broken, starts, lengths), line, 3.0 * ppm, 9.0 * ppm)
    solid = {
        WHITE_LINE: select(PolylineType.ROAD_LINE_SOLID_SINGLE_WHITE),
        YELLOW_LINE: select(PolylineType.ROAD_LINE_SOLID_SINGLE_YELLOW, PolylineType.ROAD_LINE_PASSING_DOUBLE_YELLOW),
    }
    for colour, idx in solid.items():
        _solid(surface, colour, px, idx, starts, lengths, line)
    doubles = {
        WHITE_LINE: select(PolylineType.ROAD_LINE_SOLID_DOUBLE_WHITE),
        YELLOW_LINE: select(PolylineType.ROAD_LINE_SOLID_DOUBLE_YELLOW, PolylineType.ROAD_LINE_BROKEN_DOUBLE_YELLOW),
    }
    for colour, idx in doubles.items():
        for side in (-1.0, 1.0):
            shifted = _offset(px, starts, lengths, side * max(0.15 * ppm, 1.0))
            _solid(surface, colour, shifted, idx, starts, lengths, line)

    edges = select(PolylineType.ROAD_EDGE_UNKNOWN, PolylineType.ROAD_EDGE_BOUNDARY, PolylineType.ROAD_EDGE_MEDIAN)
    _solid(surface, ROAD_EDGE, px, edges, starts, lengths, width_px(0.35, 2))
    _solid(surface, STOP_LINE, px, select(PolylineType.STOP_LINE), starts, lengths, width_px(0.4, 2))
    for i in select(PolylineType.STOP_SIGN):
        pygame.draw.circle(surface, STOP_SIGN, px[starts[i]].tolist(), max(2.0, 0.8 * ppm))


def _pick(idx: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return starts[idx], lengths[idx]


def _polygon(surface: pygame.Surface, colour: tuple[int, ...], pts: np.ndarray) -> None:
    if len(pts) >= 3:
        pygame.draw.polygon(surface, colour, pts.tolist())


def _solid(
    surface: pygame.Surface, colour: tuple[int, ...], px: np.ndarray, idx: np.ndarray,
    starts: np.ndarray, lengths: np.ndarray, width: int,
) -> None:
    for i in idx:
        pts = px[starts[i] : starts[i] + lengths[i]]
        if len(pts) >= 2:
            pygame.draw.lines(surface, colour, False, pts.tolist(), width)


def _offset(px: np.ndarray, starts: np.ndarray, lengths: np.ndarray, distance: float) -> np.ndarray:
    """Every polyline shifted sideways by `distance` pixels along its point normals."""
    tangent = np.zeros_like(px)
    if len(px) < 2:
        return px
    d = np.diff(px, axis=0)
    tangent[:-1] += d
    tangent[1:] += d
    # Differences across polyline boundaries are not tangents: remove them.
    ends = starts + lengths - 1
    inner = ends[ends < len(px) - 1]
    tangent[inner] -= d[inner]
    tangent[inner + 1] -= d[inner]
    norm = np.linalg.norm(tangent, axis=-1, keepdims=True)
    tangent = np.divide(tangent, norm, out=np.zeros_like(tangent), where=norm > 0)
    return px + distance * np.stack([-tangent[:, 1], tangent[:, 0]], -1)


def _dashed(
    surface: pygame.Surface, colour: tuple[int, ...], px: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
    width: int, dash_px: float, period_px: float,
) -> None:
    """Dashed polylines: segments split to at most half a dash, kept where arc length mod period < dash."""
    segments = _polyline_segments(px, starts, lengths)
    if segments is None:
        return
    a, b, s0 = segments
    seg_len = np.linalg.norm(b - a, axis=-1)
    pieces = np.maximum(1, np.ceil(seg_len / max(dash_px * 0.5, 1.0))).astype(np.int64)
    owner = np.repeat(np.arange(len(a)), pieces)
    first = np.cumsum(pieces) - pieces
    k = np.arange(len(owner)) - first[owner]
    f0 = (k / pieces[owner])[:, None]
    f1 = ((k + 1) / pieces[owner])[:, None]
    pa = a[owner] + (b[owner] - a[owner]) * f0
    pb = a[owner] + (b[owner] - a[owner]) * f1
    mid_s = s0[owner] + seg_len[owner] * (0.5 * (f0[:, 0] + f1[:, 0]))
    keep = np.flatnonzero(np.mod(mid_s, period_px) < dash_px)
    for p, q in zip(pa[keep].tolist(), pb[keep].tolist()):
        pygame.draw.line(surface, colour, p, q, width)


def _polyline_segments(
    px: np.ndarray, starts: np.ndarray, lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Segments (a, b) of the chosen polylines and the arc length at each segment's start."""
    keep = lengths >= 2
    starts, lengths = starts[keep], lengths[keep]
    if len(lengths) == 0:
        return None
    nseg = lengths - 1
    owner = np.repeat(np.arange(len(nseg)), nseg)
    first = np.cumsum(nseg) - nseg
    idx = starts[owner] + (np.arange(len(owner)) - first[owner])
    a, b = px[idx], px[idx + 1]
    seg_len = np.linalg.norm(b - a, axis=-1)
    cum = np.cumsum(seg_len) - seg_len
    s0 = cum - cum[first][owner]  # arc length restarts at each polyline
    return a, b, s0


# ---- dynamic layers -------------------------------------------------------------------------------
def _draw_signals(frame: pygame.Surface, scenario: Scenario, step: int, to_px: Any, ppm: float) -> None:
    if scenario.signal_valid.shape[1] == 0:
        return
    on = np.flatnonzero(scenario.signal_valid[step])
    if on.size == 0:
        return
    centres = to_px(scenario.signal_stop_point[on, :2]).tolist()
    radius = max(2.0, 1.0 * ppm)
    for c, state in zip(centres, scenario.signal_state[step, on].tolist()):
        pygame.draw.circle(frame, SIGNAL_COLOURS.get(SignalState(state), SIGNAL_COLOURS[SignalState.UNKNOWN]),
                           c, radius)


def _draw_route(overlay: pygame.Surface, route: np.ndarray, to_px: Any, ppm: float) -> None:
    if len(route) >= 2:
        pygame.draw.lines(overlay, ROUTE, False, to_px(route).tolist(), max(3, int(round(1.6 * ppm))))


def _agent_sizes(scenario: Scenario, step: int) -> np.ndarray:
    """(length, width) [N,2] at `step`; the track's largest size where the log has none then."""
    size = scenario.size[:, step, :2].astype(np.float64)
    largest = scenario.size[..., :2].max(1)
    size = np.where((size > 0).all(-1, keepdims=True), size, largest)
    types = np.clip(scenario.object_type.astype(np.int64), 0, len(ObjectType) - 1)
    return np.where((size > 0).all(-1, keepdims=True), size, _DEFAULT_SIZE[types])


def _draw_agents(
    frame: pygame.Surface, centre: np.ndarray, heading: np.ndarray, size_px: np.ndarray,
    valid: np.ndarray, controlled: np.ndarray, simulated: np.ndarray,
) -> None:
    """Oriented boxes with a heading tick; log agents first, then sim agents, controlled on top."""
    width, height = frame.get_size()
    reach = 0.5 * np.linalg.norm(size_px, axis=-1)
    visible = valid & (centre[:, 0] > -reach) & (centre[:, 0] < width + reach)
    visible &= (centre[:, 1] > -reach) & (centre[:, 1] < height + reach)
    order = np.flatnonzero(visible)
    order = order[np.argsort(controlled[order] * 2 + simulated[order], kind="stable")]
    if order.size == 0:
        return
    c, s = np.cos(heading[order]), -np.sin(heading[order])  # pixel y points down
    fwd = np.stack([c, s], -1) * (0.5 * size_px[order, :1])
    side = np.stack([-s, c], -1) * (0.5 * size_px[order, 1:])
    ctr = centre[order]
    corners = np.stack([ctr + fwd + side, ctr + fwd - side, ctr - fwd - side, ctr - fwd + side], 1)
    colours = np.where(controlled[order, None], CONTROLLED, np.where(simulated[order, None], SIMULATED, LOGGED))
    for box, tick_a, tick_b, colour in zip(corners.tolist(), ctr.tolist(), (ctr + fwd).tolist(), colours.tolist()):
        pygame.draw.polygon(frame, colour, box)
        pygame.draw.polygon(frame, OUTLINE, box, 1)
        pygame.draw.line(frame, OUTLINE, tick_a, tick_b, 2)


def _covariance_matrices(cov: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """[K,M,H,2,2] covariances from [K,M,H,2,2] or (sigma_x, sigma_y, rho) [K,M,H,3]."""
    cov = np.asarray(cov, np.float64)
    if cov.shape == (*shape, 2, 2):
        return cov
    if cov.shape == (*shape, 3):
        sx, sy, rho = cov[..., 0], cov[..., 1], cov[..., 2]
        off = rho * sx * sy
        return np.stack([np.stack([sx * sx, off], -1), np.stack([off, sy * sy], -1)], -2)
    raise ValueError(f"render: forecasts['covariances'] has shape {cov.shape}, expected {(*shape, 2, 2)} "
                     f"or {(*shape, 3)} (sigma_x, sigma_y, rho)")


def _draw_forecasts(
    overlay: pygame.Surface, forecasts: dict[str, np.ndarray], to_px: Any, ppm: float, show_covariance: bool
) -> None:
    """GMM forecasts: each mode's mean path in hue bands along time, opacity by its probability."""
    if "means" not in forecasts or "probs" not in forecasts:
        raise ValueError(f"render: forecasts needs 'means' and 'probs', got keys {sorted(forecasts)}")
    means = np.asarray(forecasts["means"], np.float64)
    probs = np.asarray(forecasts["probs"], np.float64)
    if means.ndim != 4 or means.shape[-1] != 2 or probs.shape != means.shape[:2]:
        raise ValueError(f"render: forecasts means {means.shape} / probs {probs.shape}, expected [K,M,H,2] / [K,M]")
    k, m, h, _ = means.shape
    if h == 0 or k == 0 or m == 0:
        return
    mask = np.ones(k, bool) if forecasts.get("mask") is None else np.asarray(forecasts["mask"], bool).reshape(k)
    probs = np.where(np.isfinite(probs), np.clip(probs, 0.0, None), 0.0)
    top = probs.max(1, keepdims=True)
    rel = np.divide(probs, top, out=np.zeros_like(probs), where=top > 0)
    alpha = (40 + 215 * rel).round().astype(np.int64)
    px = to_px(means)
    width, height = overlay.get_size()
    finite = np.isfinite(px).all((-1, -2))
    inside = ((px[..., 0] > -width) & (px[..., 0] < 2 * width) & (px[..., 1] > -height) & (px[..., 1] < 2 * height))
    draw = mask[:, None] & (probs > 0) & finite & inside.any(-1)
    pairs = np.argwhere(draw)
    pairs = pairs[np.argsort(rel[draw], kind="stable")]  # most likely modes drawn last, on top
    if pairs.size == 0:
        return

    chunks = min(_FORECAST_COLOUR_CHUNKS, max(1, h - 1))
    bounds = np.linspace(0, h - 1, chunks + 1).round().astype(np.int64).tolist()
    spans = [(lo, hi + 1) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]
    band_rgb = TIME_LUT[np.linspace(0, 255, chunks).round().astype(np.int64)].tolist()
    band_rgb = [rgb for rgb, (lo, hi) in zip(band_rgb, zip(bounds[:-1], bounds[1:])) if hi > lo]
    end_rgb = TIME_LUT[-1].tolist()
    line_w = max(2, int(round(0.3 * ppm)))
    dot_r = max(2.0, 0.5 * ppm)
    drawn = px[pairs[:, 0], pairs[:, 1]].tolist()  # [P][H][2], only the modes drawn
    pair_alpha = alpha[pairs[:, 0], pairs[:, 1]].tolist()
    lines, circle = pygame.draw.lines, pygame.draw.circle
    for pts, a in zip(drawn, pair_alpha):
        if h > 1:
            for (lo, hi), (r, g, b) in zip(spans, band_rgb):
                lines(overlay, (r, g, b, a), False, pts[lo:hi], line_w)
        circle(overlay, (*end_rgb, a), pts[-1], dot_r)

    if show_covariance and forecasts.get("covariances") is not None:
        _draw_ellipses(overlay, means, _covariance_matrices(forecasts["covariances"], (k, m, h)), pairs, alpha,
                       to_px)


def _draw_ellipses(
    overlay: pygame.Surface, means: np.ndarray, cov: np.ndarray, pairs: np.ndarray, alpha: np.ndarray, to_px: Any
) -> None:
    """1-sigma ellipses at a few steps of each drawn mode: mean + chol(Sigma) @ unit circle."""
    h = means.shape[2]
    stride = max(1, h // _ELLIPSES_PER_MODE)
    steps = np.arange(stride - 1, h, stride)
    sel = cov[pairs[:, 0], pairs[:, 1]][:, steps]  # [P, S, 2, 2]
    mu = means[pairs[:, 0], pairs[:, 1]][:, steps]  # [P, S, 2]
    a = np.maximum(sel[..., 0, 0], 1e-9)
    l11 = np.sqrt(a)
    l21 = sel[..., 1, 0] / l11
    l22 = np.sqrt(np.maximum(sel[..., 1, 1] - l21 * l21, 1e-9))
    theta = np.linspace(0, 2 * np.pi, _ELLIPSE_POINTS, endpoint=False)
    ux, uy = np.cos(theta), np.sin(theta)
    ex = mu[..., 0, None] + l11[..., None] * ux
    ey = mu[..., 1, None] + l21[..., None] * ux + l22[..., None] * uy
    ring = to_px(np.stack([ex, ey], -1))  # [P, S, E, 2]
    width, height = overlay.get_size()
    lo, hi = ring.min(-2), ring.max(-2)  # [P, S, 2] pixel boxes of the rings
    ok = np.isfinite(ring).all((-1, -2)) & (hi[..., 0] >= 0) & (lo[..., 0] < width) & (hi[..., 1] >= 0)
    ok &= (lo[..., 1] < height) & ((hi - lo).max(-1) >= 2)  # on screen and at least 2 px across
    colours = TIME_LUT[(steps * 255 // max(1, h - 1)).astype(np.int64)].tolist()
    pair_alpha = alpha[pairs[:, 0], pairs[:, 1]].tolist()
    polygon = pygame.draw.polygon
    for p, j in np.argwhere(ok).tolist():
        polygon(overlay, (*colours[j], pair_alpha[p]), ring[p, j].tolist(), 1)
