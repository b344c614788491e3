"""SceneBatch: the engine under every MPPReplay env: B scenes x A controlled agents stepped as arrays.

It owns the SimState, per-scene maps, sim agents, dynamics, closed-loop metrics, rewards and the
forecasts; the Gymnasium, vector and PettingZoo envs only translate its `[B, A, ...]` arrays.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from mpp_env.data.enums import IS_LANE, IS_ROAD_EDGE, ObjectType
from mpp_env.data.scenario import Scenario, ScenarioError
from mpp_env.envs import kernels
from mpp_env.envs.config import EnvConfig
from mpp_env.envs.reward import REWARD_TERMS, TERM_CLIPS, TTC_SAMPLES
from mpp_env.envs.road import SceneMap, put_padded, scene_map
from mpp_env.metrics import closed_loop as cl
from mpp_env.sim import agents as sim_agents
from mpp_env.sim.arrays import gather
from mpp_env.sim.dynamics import (
    AgentPose,
    BicycleModel,
    PoseArrays,
    bicycle_expert_rows,
    bicycle_step_rows,
    expert_action,
    make_dynamics,
    pure_pursuit_curvature,
    valid_index,
)
from mpp_env.sim.state import SimState, put_scene, remove_late_entrants, single_scene, stack_scenes

# Per-scenario caches: 256 holds the whole default dataset (240 scenes, about 0.5 MB each prepared);
# a WOMD-sized map is ~1.5 MB.
_MAP_CACHE_SIZE = 256
_PREPARED_CACHE_SIZE = 256
_IMAGE_CACHE_BYTES = 256 * 2**20  # loaded-slot images (~0.16 MB each on the default data)
# SimState's simulated tracks (its first fields: xy, heading, speed, valid): at a load they hold the log up to the
# episode's start and zeros after it, so an image keeps only those first columns (an eighth of the tracks' bytes on
# the default data) and a load from it zeroes the rest.
_TRACK_FIELDS = 4
# The maps' atlas (MapAtlas) is rebuilt with the loaded and the most recently cached maps (half of it) past this
# (~81 B a segment: the default data's 240 maps ~47 MB, a WOMD-sized map ~2.4 MB).
_ATLAS_BYTES = 256 * 2**20
_ATLAS_SEGMENT_BYTES = 81  # table 40, a 16, b 16, type 8, a block's box and count per segment 1.25
_KINEMATIC_LIMITS = cl.KinematicLimits()
# reward_rows' clips [3, 2]: progress, log divergence, comfort (reward.TERM_CLIPS).
_TERM_CLIPS = np.array([TERM_CLIPS[k] for k in ("progress", "log_divergence", "comfort")], np.float64)
_CURRENT_FIELDS = ("xy", "heading", "speed", "valid")
_STATE_FIELDS = tuple(f.name for f in fields(SimState))
_STATE_ARRAYS = operator.attrgetter(*_STATE_FIELDS)  # a SimState -> its field arrays, in that order
_EXPERT_LOOKAHEAD = (3.0, 10)  # expert_action's default lookahead (metres, steps), as its kernel takes it


def take(arr: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """arr [B,N,...] at agent indices idx [B,...] -> [B,...,arr's trailing dims] (negative indices read agent 0)."""
    bidx = np.arange(arr.shape[0]).reshape((-1,) + (1,) * (idx.ndim - 1))
    return arr[bidx, np.maximum(idx, 0)]


def to_frame(xy: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Points [B,A,...,2] into the frames (origin [B,A,2], heading [B,A])."""
    extra = xy.ndim - origin.ndim
    o = origin.reshape(origin.shape[:2] + (1,) * extra + (2,))
    c = np.cos(heading).reshape(heading.shape + (1,) * extra)
    s = np.sin(heading).reshape(heading.shape + (1,) * extra)
    d = xy - o
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def choose_controlled(sc: Scenario, agent: str | int, rng: np.random.Generator, cap: int = 1) -> np.ndarray:
    """Track indices the policy controls: `sdc`, a track index, `random` (a tracks_to_predict agent) or `all`.

    Eligible agents are valid at current_index. `sdc` falls back to the first eligible
    tracks_to_predict agent, then the first eligible vehicle, when the scene has no valid sdc.
    `all` takes every vehicle valid at the start with a logged future (sdc first), up to `cap`.
    """
    t0 = sc.current_index
    ok = sc.valid[:, t0]
    vehicles = np.nonzero(ok & (sc.object_type == int(ObjectType.VEHICLE)))[0]
    ttp = [int(i) for i in sc.tracks_to_predict if ok[i]]

    def fallback() -> np.ndarray:
        if 0 <= sc.sdc_index and ok[sc.sdc_index]:
            return np.array([sc.sdc_index])
        pool = ttp or list(vehicles) or list(np.nonzero(ok)[0])
        if not pool:
            raise ScenarioError(f"scenario {sc.scenario_id!r}: no agent is valid at current_index {t0} to control")
        return np.array([pool[0]])

    if agent == "sdc":
        return fallback()
    if agent == "random":
        pool = ttp or list(vehicles)
        return np.array([int(rng.choice(pool))]) if pool else fallback()
    if agent == "all":
        future = sc.valid[:, t0 + 1:].any(1) if t0 + 1 < sc.num_steps else np.zeros(sc.num_tracks, bool)
        pick = [int(i) for i in vehicles if future[i]]
        if sc.sdc_index in pick:
            pick.remove(sc.sdc_index)
            pick.insert(0, sc.sdc_index)
        return np.array(pick[:cap] if pick else fallback(), np.int64)
    if isinstance(agent, int | np.integer):
        if not 0 <= agent < sc.num_tracks or not ok[agent]:
            raise ScenarioError(f"scenario {sc.scenario_id!r}: agent {agent} is not a track valid at step {t0}")
        return np.array([int(agent)])
    raise ValueError(f"agent must be 'sdc', 'random', 'all' or a track index, got {agent!r}")


def _grow(arr: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
    """arr zero-padded along its non-batch axes to `tail`."""
    return np.pad(arr, [(0, 0)] + [(0, want - have) for want, have in zip(tail, arr.shape[1:])])


@dataclass
class RoadCandidates:
    """Per controlled agent, the map segments near it [B,A,C] (C = road_candidates): what the candidate search
    found, kept until the agent moves farther than `reach` from where the search ran."""

    index: np.ndarray  # [B,A,C] int64 map segment index (index order)
    mask: np.ndarray  # [B,A,C] bool, True where a segment fills the slot
    center: np.ndarray  # [B,A,2] where the search ran
    reach: np.ndarray  # [B,A] the candidates stay the C nearest within this distance of `center` (-1: none yet)
    a: np.ndarray  # [B,A,C,2] segment start points
    b: np.ndarray  # [B,A,C,2] segment end points
    type: np.ndarray  # [B,A,C] int64 polyline type
    lane: np.ndarray  # [B,A,C] bool, a lane centre
    edge: np.ndarray  # [B,A,C] bool, a road edge
    distance: np.ndarray  # [B,A,C] the agent's current distance to each candidate
    fraction: np.ndarray  # [B,A,C] where along each candidate its closest point lies, in [0, 1]
    segments: cl.Segments  # the candidates prepared for distance queries (each field [B,A,C], contiguous)
    order: kernels.RoadOrder | None = None  # the road observation's last picks (its next search's start)

    @staticmethod
    def empty(b: int, a: int, c: int) -> RoadCandidates:
        segments = cl.Segments(*(np.zeros((b, a, c)) for _ in range(4)), np.full((b, a, c), 1e-12))
        return RoadCandidates(np.zeros((b, a, c), np.int64), np.zeros((b, a, c), bool), np.zeros((b, a, 2)),
                              np.full((b, a), -1.0), np.zeros((b, a, c, 2)), np.zeros((b, a, c, 2)),
                              np.zeros((b, a, c), np.int64), np.zeros((b, a, c), bool), np.zeros((b, a, c), bool),
                              np.zeros((b, a, c)), np.zeros((b, a, c)), segments)

    @property
    def segment_fields(self) -> tuple[np.ndarray, ...]:
        """(ax, ay, abx, aby, ab2) of `segments`, the kernels' flat form."""
        sg = self.segments
        return sg.ax, sg.ay, sg.abx, sg.aby, sg.ab2

    def kernel_arrays(self) -> tuple:
        """The arrays as the kernels take them: a plain tuple in kernels.CandidateArrays' order (the same arrays:
        kernels write them in place)."""
        return (self.index, self.mask, self.center, self.reach, self.a, self.b, self.type, self.lane, self.edge,
                self.segment_fields)


@dataclass
class MapAtlas:
    """Every map in use, its segments one map after another (each starting at a multiple of kernels.SEGMENT_BLOCK,
    so that its blocks do too), and each scene slot's map as (offset, length) into them: a load points its slot at
    its map instead of copying the map into a padded [B,S] row. `size` is the padding those rows had (the most
    segments of any map loaded so far): the candidate search still sees each map padded to it, so its results are
    the padded rows' exactly."""

    table: np.ndarray  # [5,cap] ax, ay, abx, aby, ab2 (ab2 at least 1e-12) packed for the candidate search
    a: np.ndarray  # [cap,2] start points
    b: np.ndarray  # [cap,2] end points
    type: np.ndarray  # [cap] int64 polyline type
    block_box: np.ndarray  # [cap / SEGMENT_BLOCK, 4] bounding box of each block of consecutive segments of a map
    block_count: np.ndarray  # [cap / SEGMENT_BLOCK] int64 real segments per block
    offset: np.ndarray  # [B] int64 each slot's map's first segment
    length: np.ndarray  # [B] int64 each slot's map's segments
    size: int = 1
    used: int = 0
    where: dict[str, tuple[int, int]] = field(default_factory=dict)  # map key -> (offset, length)

    @staticmethod
    def empty(b: int, capacity: int = 4096) -> MapAtlas:
        k = capacity // kernels.SEGMENT_BLOCK
        return MapAtlas(np.ones((5, capacity)), np.zeros((capacity, 2)), np.zeros((capacity, 2)),
                        np.zeros(capacity, np.int64), np.zeros((k, 4)), np.zeros(k, np.int64), np.zeros(b, np.int64),
                        np.zeros(b, np.int64))

    def kernel_arrays(self) -> tuple:
        """The arrays as the kernels take them: a plain tuple in kernels.MapArrays' order."""
        return (self.table, self.a, self.b, self.type, self.block_box, self.block_count, self.offset, self.length,
                self.size)

    def place(self, key: str, m: SceneMap) -> tuple[int, int]:
        """(offset, length) of map `m` (named `key`) in the atlas, added (with its blocks' boxes) if not there."""
        hit = self.where.get(key)
        if hit is not None:
            return hit
        n = len(m.seg_type)
        block = kernels.SEGMENT_BLOCK
        need = -(-n // block) * block
        if self.used + need > self.table.shape[1]:
            self._reserve(max(2 * self.table.shape[1], self.used + need))
        o = self.used
        self.table[:, o: o + n] = m.prepared
        np.maximum(self.table[4, o: o + n], 1e-12, out=self.table[4, o: o + n])
        self.a[o: o + n], self.b[o: o + n], self.type[o: o + n] = m.seg_a, m.seg_b, m.seg_type
        nb = need // block
        boxes, counts = np.zeros((1, nb, 4)), np.zeros((1, nb), np.int64)
        kernels.segment_blocks(np.ascontiguousarray(self.table[None, :, o: o + need]), np.arange(need)[None] < n,
                               np.zeros(1, np.int64), boxes, counts)
        self.block_box[o // block: o // block + nb], self.block_count[o // block: o // block + nb] = boxes[0], counts[0]
        self.used += need
        self.where[key] = (o, n)
        return o, n

    def _reserve(self, capacity: int) -> None:
        """Grow the atlas' arrays to `capacity` segments (a multiple of SEGMENT_BLOCK), keeping what they hold."""
        capacity = -(-capacity // kernels.SEGMENT_BLOCK) * kernels.SEGMENT_BLOCK
        old = self.table.shape[1]

        def grown(arr: np.ndarray, axis: int, scale: int = 1) -> np.ndarray:
            shape = list(arr.shape)
            shape[axis] = capacity // scale
            out = np.zeros(shape, arr.dtype)
            out[(slice(None),) * axis + (slice(0, old // scale),)] = arr
            return out

        self.table, self.a, self.b = grown(self.table, 1), grown(self.a, 0), grown(self.b, 0)
        self.type = grown(self.type, 0)
        self.block_box = grown(self.block_box, 0, kernels.SEGMENT_BLOCK)
        self.block_count = grown(self.block_count, 0, kernels.SEGMENT_BLOCK)

    def compact(self, keep: dict[str, SceneMap]) -> None:
        """Rebuild with only the maps `keep` (key -> map; every slot's included): the dropped maps' room freed."""
        self.where, self.used = {}, 0
        for key, m in keep.items():
            self.place(key, m)


@dataclass
class Signals:
    """Every scene's traffic signals [B,G], zero-padded along G."""

    xy: np.ndarray  # [B,G,2] stop points
    group: np.ndarray  # [B,T,G] int64 signal state per log step
    valid: np.ndarray  # [B,T,G] bool

    @staticmethod
    def empty(b: int) -> Signals:
        return Signals(np.zeros((b, 1, 2)), np.zeros((b, 1, 1), np.int64), np.zeros((b, 1, 1), bool))


@dataclass
class ControlledLog:
    """The controlled agents' per-episode constants [B,A,...] (their log, size, valid-step index, logged path),
    written per loaded slot: the hot paths index these instead of gathering from the state every step."""

    size: np.ndarray  # [B,A,2] length, width
    log_xy: np.ndarray  # [B,A,T,2] logged positions
    log_heading: np.ndarray  # [B,A,T]
    log_valid: np.ndarray  # [B,A,T] bool
    next_valid: np.ndarray  # [B,A,T] int64 first valid logged step at or after each step (T where none)
    last_valid: np.ndarray  # [B,A] int64 last valid logged step
    path_xy: np.ndarray  # [B,A,T,2] the logged path (sim.agents.logged_paths: the route)
    path_s: np.ndarray  # [B,A,T] arc length along it
    path_count: np.ndarray  # [B,A] int64 points on the path

    @staticmethod
    def empty(b: int, a: int, t: int) -> ControlledLog:
        return ControlledLog(np.zeros((b, a, 2)), np.zeros((b, a, t, 2)), np.zeros((b, a, t)),
                             np.zeros((b, a, t), bool), np.zeros((b, a, t), np.int64), np.zeros((b, a), np.int64),
                             np.zeros((b, a, t, 2)), np.zeros((b, a, t)), np.zeros((b, a), np.int64))

    def arrays(self) -> list[np.ndarray]:
        return [getattr(self, f.name) for f in fields(self)]


@dataclass
class IdmState:
    """The IDM sim agents' state [B,N]: where each agent is along its logged path, and its speed."""

    path_position: np.ndarray  # [B,N] arc length along the agent's logged path (sim.agents.LoggedPaths.s)
    speed: np.ndarray  # [B,N] m/s

    @staticmethod
    def empty(b: int, n: int) -> IdmState:
        return IdmState(np.zeros((b, n)), np.zeros((b, n)))


# The tracking expert: log steps searched either side of the scene's step for the logged point nearest the vehicle
# (a roundabout's log passes near its own earlier points), the time over which it closes a speed error, and how far
# ahead in the log (steps) it steers to (pure pursuit).
TRACK_WINDOW = 30
TRACK_SPEED_TIME = 1.0  # s
TRACK_LOOKAHEAD = 10


def tracking_action(pose: PoseArrays, log_xy: np.ndarray, log_speed: np.ndarray, log_valid: np.ndarray,
                    index: tuple[np.ndarray, np.ndarray], step: np.ndarray, limits: Any) -> np.ndarray:
    """[B,A,2] bicycle actions of a smooth tracker of each vehicle's log ([B,A,T] arrays, `index` valid_index's):
    from the valid logged point nearest the vehicle (within TRACK_WINDOW steps of the scene's step [B]), close the
    gap to the logged speed there over TRACK_SPEED_TIME and steer by pure pursuit to the logged point
    TRACK_LOOKAHEAD steps further on. Unlike the inverse-dynamics expert it asks for little where the vehicle is a
    little off its log, so its actions label off-log states (a DAgger teacher)."""
    xy, heading, speed = pose
    b, a, t = log_valid.shape
    first_at_or_after, last_valid = index
    window = np.clip(step[:, None] + np.arange(-TRACK_WINDOW, TRACK_WINDOW + 1)[None], 0, t - 1)  # [B,W]
    bi, ai = np.arange(b)[:, None, None], np.arange(a)[None, :, None]
    near = window[:, None, :]
    dist = np.where(log_valid[bi, ai, near], np.linalg.norm(log_xy[bi, ai, near] - xy[:, :, None], axis=-1), np.inf)
    nearest = np.take_along_axis(np.broadcast_to(near, dist.shape), np.argmin(dist, -1)[..., None], -1)[..., 0]
    bi, ai = bi[..., 0], ai[..., 0]
    accel = (log_speed[bi, ai, nearest] - speed) / TRACK_SPEED_TIME
    ahead = first_at_or_after[bi, ai, np.minimum(nearest + TRACK_LOOKAHEAD, t - 1)]
    ahead = np.where(ahead >= t, last_valid, ahead)
    curvature = pure_pursuit_curvature(xy, heading, log_xy[bi, ai, ahead], 1.0)
    return np.stack([np.clip(accel / limits.max_accel, -1.0, 1.0),
                     np.clip(curvature / limits.max_curvature, -1.0, 1.0)], -1)


class SceneBatch:
    """B scene slots with A controlled-agent slots each; `load` a scenario into a slot, `step` all at once."""

    def __init__(self, cfg: EnvConfig, num_scenes: int, num_controlled: int = 1, predictor: Any = None):
        self.cfg = cfg
        self.B, self.A = num_scenes, num_controlled
        self.dynamics = make_dynamics(cfg.dynamics)
        self.action_dim = len(self.dynamics.action_names)
        self.predictor = predictor  # an envs.prediction.Forecaster or None
        self.state: SimState | None = None
        self.scenarios: list[Scenario | None] = [None] * num_scenes
        self._maps: dict[str, SceneMap] = {}
        self._prepared: dict[tuple, tuple] = {}
        self._starts: dict[tuple, tuple] = {}  # first-step road candidates and route start per prepared key
        # Per prepared key: (the slot arrays' shapes, the slot's rows of them right after its load, bytes, and for a
        # packed image the bytes per agent of each simulated track it holds).
        self._images: dict[tuple, tuple[tuple, Any, int, np.ndarray | None]] = {}
        self._image_bytes = 0
        self._bytes: tuple[list[np.ndarray], tuple] | None = None  # _slot_bytes' layout and the arrays it is of
        b, a = num_scenes, num_controlled
        # The controlled agents [B,A]: slot a of scene b drives track ctrl[b, a] (-1: an empty slot).
        self.ctrl = np.full((b, a), -1, np.int64)
        self.ctrl_mask = np.zeros((b, a), bool)  # the slot holds an agent (ctrl >= 0)
        self.active = np.zeros((b, a), bool)  # ... still in play (a multi-agent episode ends agents one by one)
        self.goal_xy = np.zeros((b, a, 2))  # the last valid logged position
        self.route_s0 = np.zeros((b, a))  # arc length along the logged route at the episode start
        self.route_len = np.ones((b, a))  # the route's length from there to its end (>= 1 mm)
        self.progress = np.zeros((b, a))  # arc length reached so far
        self.goal_given = np.zeros((b, a), bool)  # the goal reward was given this episode
        self.metrics = cl.EpisodeMetrics((b, a))
        self._reward_weights = cfg.reward_weights
        self._weight_row = np.array([float(self._reward_weights[k]) for k in REWARD_TERMS])  # in REWARD_TERMS order
        self.step_metrics: dict[str, np.ndarray] = {}
        self.candidates = RoadCandidates.empty(b, a, cfg.road_candidates)
        self.scene_index = np.arange(b)  # [B] 0..B-1, beside per-scene indices
        self._scene_of_slot = self.scene_index[:, None]  # [B,1] beside [B,A] indices
        self._slot_index = np.arange(a)[None]  # [1,A] 0..A-1
        self.map = MapAtlas.empty(b)
        self._slot_maps: list[tuple[str, SceneMap] | None] = [None] * b  # each slot's map (key, map)
        self.signals = Signals.empty(b)
        # Every agent's logged path [B,N,T] for IDM sim agents. Only with sim_agents="idm" does every load keep all of
        # them current; under other sim agents a slot loaded from an episode image keeps the last full load's
        # xy and s (an image leaves them out: a third of its bytes). The controlled agents' paths are
        # `controlled_paths`, current after every load.
        self.paths: sim_agents.LoggedPaths | None = None
        self.idm: IdmState | None = None  # with sim_agents="idm"; [B,N] at the state's padding
        self._now: dict[str, np.ndarray] = {}
        self.ctrl_track = np.zeros((b, a), np.int64)  # ctrl with empty slots reading agent 0 (as `take` does)
        self.ctrl_log: ControlledLog | None = None  # sized at the first load
        self.controlled_paths: sim_agents.LoggedPaths | None = None  # [B,A,T] logged paths of the controlled agents
        self.route_total: np.ndarray | None = None  # [B,A,1] their arc length
        self.tick = 0  # steps since every slot was last loaded: the clock batched forecast refreshes follow
        self.loads = 0  # load() calls so far
        # Observed acceleration / yaw rate are zero at an episode's first step unless the loaded history is
        # the scene's real past (a live simulation reloaded each step).
        self.kinematics_from_history = False

    def now(self, name: str) -> np.ndarray:
        """State field `name` at each scene's current step [B,N,...], cached until the state changes."""
        arr = self._now.get(name)
        if arr is None:
            if name in _CURRENT_FIELDS:
                self._fill_now()
                return self._now[name]
            arr = self._now[name] = self.state.at(name)
        return arr

    def _fill_now(self) -> None:
        """Cache the current xy, heading, speed, valid of every agent and the controlled agents' pose (one pass)."""
        st = self.state
        xy, heading, speed, valid, cxy, ch, cs = kernels.current(st.xy, st.heading, st.speed, st.valid, st.step,
                                                                 self.ctrl_track)
        self._now.update(xy=xy, heading=heading, speed=speed, valid=valid, ctrl_pose=(cxy, ch, cs))

    # ---- loading ------------------------------------------------------------------------
    @staticmethod
    def _map_key(sc: Scenario) -> str:
        return f"{sc.scenario_id}/{sc.num_map_points}/{sc.num_polylines}"

    def _scene_map(self, sc: Scenario) -> SceneMap:
        key = self._map_key(sc)
        m = self._maps.get(key)
        if m is None:
            if len(self._maps) >= _MAP_CACHE_SIZE:
                self._maps.pop(next(iter(self._maps)))
            m = self._maps[key] = scene_map(sc)
        return m

    @staticmethod
    def _prepared_key(sc: Scenario, ctrl: np.ndarray) -> tuple:
        return (sc.scenario_id, sc.num_tracks, sc.num_steps, tuple(np.asarray(ctrl).tolist()))

    def _prepare(self, sc: Scenario, ctrl: np.ndarray, cacheable: bool = True
                 ) -> tuple[dict[str, np.ndarray], tuple[np.ndarray, ...]]:
        """The scene's SimState fields and logged paths / IDM start (cached unless not `cacheable`)."""
        key = self._prepared_key(sc, ctrl)
        hit = self._prepared.get(key) if cacheable else None
        if hit is not None:
            return hit
        mask = np.zeros(sc.num_tracks, bool)
        mask[ctrl] = True
        simulated = ~mask & sc.valid[:, sc.current_index] & (self.cfg.sim_agents != "log")
        single = single_scene(sc, mask, simulated)
        if self.cfg.late_entrants == "remove":
            remove_late_entrants(single, sc.current_index)
        one = stack_scenes([single])
        paths = sim_agents.logged_paths(one)
        s0, v0 = sim_agents.idm_start(one, paths)
        hit = (single, (paths.xy[0], paths.s[0], paths.count[0], paths.desired_speed[0], s0[0], v0[0]))
        if not cacheable:
            return hit
        if len(self._prepared) >= _PREPARED_CACHE_SIZE:
            self._prepared.pop(next(iter(self._prepared)))
        self._prepared[key] = hit
        return hit

    def load(self, slots: list[int], scenarios: list[Scenario], controlled: list[np.ndarray],
             cacheable: bool = True, new_episode: bool = True) -> None:
        """Put scenarios into slots, each with its controlled track indices (at most A).

        `cacheable=False` for scenes whose content changes under the same scenario id (a live simulation
        reloaded each step: only its map is cached); `new_episode=False` keeps the forecaster's per-agent
        road encodings of those slots (the same agents, a step later)."""
        self._now = {}
        self.loads += 1
        if len(set(slots)) == self.B:
            self.tick = 0
        controlled = [np.asarray(c, np.int64)[: self.A] for c in controlled]
        if cacheable and self._load_images(slots, scenarios, controlled):
            self._after_load(slots, cacheable, new_episode)
            return
        prepared = [self._prepare(sc, ctrl, cacheable) for sc, ctrl in zip(scenarios, controlled)]
        if self.state is None:
            if sorted(slots) != list(range(self.B)):
                raise ValueError("the first load must fill every slot")
            order = np.argsort(slots)
            slots, scenarios, controlled, prepared = ([x[i] for i in order] for x in (slots, scenarios, controlled,
                                                                                          prepared))
            self.state = stack_scenes([p[0] for p in prepared])
        else:
            for b, (single, _) in zip(slots, prepared):
                self.state = put_scene(self.state, b, single)
        self._load_paths(slots, [p[1] for p in prepared])
        for b, sc, ctrl in zip(slots, scenarios, controlled):
            self._load_slot(b, sc, ctrl)
        rows = np.asarray(slots)
        self._load_controlled(rows)
        # The nearest-segment candidates and route start at the first step are fixed per scene: cached.
        keys = [self._prepared_key(sc, ctrl) for sc, ctrl in zip(scenarios, controlled)]
        starts = [self._starts.get(k) if cacheable else None for k in keys]
        miss = np.array([s is None for s in starts])
        if miss.any():
            self._refresh_candidates(force_rows=rows[miss])
            self.route_s0[rows[miss]] = self._progress_at(rows[miss])
        for b, k, start in zip(rows, keys, starts):
            if start is None:
                if cacheable:
                    if len(self._starts) >= _PREPARED_CACHE_SIZE:
                        self._starts.pop(next(iter(self._starts)))
                    self._starts[k] = tuple(arr[b].copy() for arr in self._start_arrays())
            else:
                for arr, value in zip(self._start_arrays(), start):
                    arr[b] = value
        c = self.ctrl_log
        route_total = gather(c.path_s[rows], np.maximum(c.path_count[rows] - 1, 0)[..., None], -1)[..., 0]
        self.route_len[rows] = np.maximum(route_total - self.route_s0[rows], 1e-3)
        self.progress[rows] = self.route_s0[rows]
        if cacheable:
            self._keep_images(rows, keys)
        self._after_load(slots, cacheable, new_episode)

    def _after_load(self, slots: list[int], cacheable: bool, new_episode: bool) -> None:
        """What every load ends with: derived [B,A] views, the slots' episode metrics, the forecaster."""
        self._now = {}
        rows = np.asarray(slots)
        where = int(rows[0]) if rows.size == 1 else rows  # one slot (the usual autoreset): a plain index is cheaper
        for value in self.step_metrics.values():  # a new episode has no step metrics yet (others keep theirs)
            value[where] = 0
        self.ctrl_track = np.maximum(self.ctrl, 0)
        c = self.ctrl_log
        self.controlled_paths = sim_agents.LoggedPaths(c.path_xy, c.path_s, c.path_count,
                                                       self.paths.desired_speed[self._scene_of_slot, self.ctrl_track])
        last = np.maximum(c.path_count - 1, 0)
        self.route_total = c.path_s[self._scene_of_slot, self._slot_index, last][..., None]
        self.metrics.reset(where, self.route_len)
        if self.predictor is not None:
            self.predictor.reset_slots(self, slots, cacheable, new_episode)

    def _slot_arrays(self) -> list[np.ndarray]:
        """Every [B,...] array a load writes one row of (the state, paths, signals, controlled agents' constants,
        first-step candidates, route start): a loaded slot's rows of these (with its map's place in the atlas) are
        its whole episode start. Every agent's path points and arc lengths only with IDM sim agents, the only
        readers of the paths of agents not controlled (see `paths`)."""
        st = self.state
        p = self.paths
        sg = self.signals
        every_path = (p.xy, p.s) if self.cfg.sim_agents == "idm" else ()
        return [*_STATE_ARRAYS(st), *every_path, p.count, p.desired_speed,
                self.idm.path_position, self.idm.speed, sg.xy, sg.group, sg.valid, self.ctrl, self.ctrl_mask,
                self.active, self.goal_xy, self.goal_given,
                *self.ctrl_log.arrays(), *self._start_arrays(), self.route_len, self.progress]

    def _slot_bytes(self) -> tuple[tuple, tuple[np.ndarray, ...], np.ndarray, tuple[np.ndarray, ...]] | None:
        """(shapes, byte views [B, row bytes] of every slot array but the simulated tracks, each one's byte offset
        within an image's rows, byte views [B, N, bytes per agent] of the tracks) of the current slot arrays (kept
        until an array is replaced), or None when one is not C-contiguous."""
        arrays = self._slot_arrays()
        hit = self._bytes
        if hit is not None and len(hit[0]) == len(arrays) and all(map(operator.is_, hit[0], arrays)):
            return hit[1]
        if not all(arr.flags.c_contiguous for arr in arrays):
            return None
        tracks = tuple(arr.reshape(self.B, arr.shape[1], -1).view(np.uint8) for arr in arrays[:_TRACK_FIELDS])
        views = tuple(arr.reshape(self.B, -1).view(np.uint8) for arr in arrays[_TRACK_FIELDS:])
        offsets = np.cumsum([0] + [v.shape[1] for v in views], dtype=np.int64)
        layout = (tuple(arr.shape for arr in arrays), views, offsets, tracks)
        self._bytes = (arrays, layout)
        return layout

    def _packed_image(self, layout: tuple, b: int) -> tuple[np.ndarray, np.ndarray]:
        """(slot b's image, the bytes per agent it holds of each simulated track): the tracks' columns up to the
        episode's start, then every other slot array's row. All columns where one after the start is not zero."""
        t_count = self.state.num_steps
        tracks = layout[3]
        steps = int(self.state.start_step[b]) + 1
        widths = np.array([steps * (tr.shape[2] // t_count) for tr in tracks], np.int64)
        if any(tr[b, :, w:].any() for tr, w in zip(tracks, widths)):
            widths = np.array([tr.shape[2] for tr in tracks], np.int64)
        parts = [tr[b, :, :w].reshape(-1) for tr, w in zip(tracks, widths)] + [v[b] for v in layout[1]]
        return np.concatenate(parts), widths

    def _keep_images(self, rows: np.ndarray, keys: list[tuple]) -> None:
        """Remember the just-loaded rows of every slot array (at the current padding) per prepared key, packed into
        one byte buffer per image (_packed_image) where every array is C-contiguous, else as row copies."""
        layout = self._slot_bytes()
        arrays = self._slot_arrays()
        shapes = (tuple(arr.shape for arr in arrays), self.map.size)
        for b, key in zip(rows, keys):
            if layout is not None:
                image, widths = self._packed_image(layout, int(b))
                size = image.nbytes
            else:
                image, widths = [arr[b].copy() for arr in arrays], None
                size = sum(x.nbytes for x in image)
            old = self._images.pop(key, None)
            if old is not None:
                self._image_bytes -= old[2]
            while self._images and self._image_bytes + size > _IMAGE_CACHE_BYTES:
                self._image_bytes -= self._images.pop(next(iter(self._images)))[2]
            self._images[key] = (shapes, image, size, widths)
            self._image_bytes += size

    def _load_images(self, slots: list[int], scenarios: list[Scenario], controlled: list[np.ndarray]) -> bool:
        """Load every slot from its remembered image (one kernel call per slot copying every array's row from the
        packed image) if all have one at this padding."""
        if self.state is None or not self._images:
            return False
        hits = [self._images.get(self._prepared_key(sc, ctrl)) for sc, ctrl in zip(scenarios, controlled)]
        if any(h is None for h in hits):
            return False
        layout = self._slot_bytes()
        shapes = (layout[0] if layout is not None else tuple(arr.shape for arr in self._slot_arrays()), self.map.size)
        if any(h[0] != shapes or (layout is None and isinstance(h[1], np.ndarray)) for h in hits):
            return False
        for b, sc, (_, image, _, widths) in zip(slots, scenarios, hits):
            self.scenarios[b] = sc
            self._use_map(b, sc)
            if isinstance(image, np.ndarray):
                kernels.copy_rows(layout[3], widths, layout[1], b, image, layout[2])
            else:
                for arr, row in zip(self._slot_arrays(), image):
                    arr[b] = row
        return True

    def _start_arrays(self) -> tuple[np.ndarray, ...]:
        """The [B,...] arrays a cached episode start restores: candidates (with their gathered segments), route s0."""
        c = self.candidates
        return (c.index, c.mask, c.center, c.reach, self.route_s0, c.a, c.b, c.type, c.lane, c.edge,
                *c.segment_fields)

    def _load_paths(self, slots: list[int], paths: list[tuple[np.ndarray, ...]]) -> None:
        """Logged paths (for routes and IDM) and IDM state of the loaded slots, kept at the state's padding."""
        st = self.state
        n, t = st.num_agents, st.num_steps
        if self.paths is None:
            self.paths = sim_agents.LoggedPaths(np.zeros((self.B, n, t, 2)), np.zeros((self.B, n, t)),
                                                np.zeros((self.B, n), np.int64), np.zeros((self.B, n)))
            self.idm = IdmState.empty(self.B, n)
        elif self.paths.s.shape[1:] != (n, t):
            p = self.paths
            self.paths = sim_agents.LoggedPaths(_grow(p.xy, (n, t, 2)), _grow(p.s, (n, t)), _grow(p.count, (n,)),
                                                _grow(p.desired_speed, (n,)))
            self.idm = IdmState(_grow(self.idm.path_position, (n,)), _grow(self.idm.speed, (n,)))
        targets = (self.paths.xy, self.paths.s, self.paths.count, self.paths.desired_speed, self.idm.path_position,
                   self.idm.speed)
        for b, values in zip(slots, paths):
            for arr, val in zip(targets, values):
                arr[b] = 0
                arr[(b,) + tuple(slice(0, k) for k in val.shape)] = val
            # Padded time steps repeat the path's last point, as logged_paths pads.
            nb, tb = values[1].shape
            if tb < t:
                self.paths.xy[b, :nb, tb:] = values[0][:, -1:]
                self.paths.s[b, :nb, tb:] = values[1][:, -1:]

    def _load_slot(self, b: int, sc: Scenario, ctrl: np.ndarray) -> None:
        st = self.state
        self.scenarios[b] = sc
        m = self._use_map(b, sc)
        self.signals.xy = put_padded(self.signals.xy, b, m.signal_xy)
        self.signals.group = put_padded(self.signals.group, b, m.signal_group, (0, 1))
        self.signals.valid = put_padded(self.signals.valid, b, m.signal_valid, (0, 1))
        self.ctrl[b] = -1
        self.ctrl[b, : len(ctrl)] = ctrl
        self.ctrl_mask[b] = self.ctrl[b] >= 0
        self.active[b] = self.ctrl_mask[b]
        idx = self.ctrl[b : b + 1]
        valid = take(st.log_valid[b : b + 1], idx)[0]  # [A,T]
        last = np.where(valid.any(-1), st.num_steps - 1 - np.argmax(valid[:, ::-1], -1), 0)
        self.goal_xy[b] = take(st.log_xy[b : b + 1], idx)[0][np.arange(self.A), last]
        self.goal_given[b] = False

    def _use_map(self, b: int, sc: Scenario) -> SceneMap:
        """Point slot b at the map of `sc` in the atlas (placed there if new; the atlas rebuilt with only the
        cached and loaded maps when it outgrows _ATLAS_BYTES); returns the map."""
        key = self._map_key(sc)
        m = self._scene_map(sc)
        atlas = self.map
        if key not in atlas.where and (atlas.used + len(m.seg_type)) * _ATLAS_SEGMENT_BYTES > _ATLAS_BYTES:
            keep = dict(x for x in self._slot_maps if x is not None)
            room = _ATLAS_BYTES // (2 * _ATLAS_SEGMENT_BYTES) - sum(len(x.seg_type) for x in keep.values())
            for other, om in reversed(self._maps.items()):  # then the most recently cached, up to half the budget
                room -= len(om.seg_type)
                if room < 0:
                    break
                keep.setdefault(other, om)
            atlas.compact(keep)
            for slot, x in enumerate(self._slot_maps):
                if x is not None:
                    atlas.offset[slot], atlas.length[slot] = atlas.where[x[0]]
        atlas.offset[b], atlas.length[b] = atlas.place(key, m)
        atlas.size = max(atlas.size, len(m.seg_type))
        self._slot_maps[b] = (key, m)
        return m

    def _load_controlled(self, rows: np.ndarray) -> None:
        """The per-episode constants of the controlled agents of `rows` (all rows when the padding changed)."""
        st = self.state
        self.ctrl_track = np.maximum(self.ctrl, 0)
        t = st.num_steps
        if self.ctrl_log is None or self.ctrl_log.log_valid.shape[2] != t:
            self.ctrl_log = ControlledLog.empty(self.B, self.A, t)
            rows = np.arange(self.B)
        c = self.ctrl_log
        bi, ci = rows[:, None], self.ctrl_track[rows]
        c.size[rows] = st.size[bi, ci]
        c.log_xy[rows] = st.log_xy[bi, ci]
        c.log_heading[rows] = st.log_heading[bi, ci]
        c.log_valid[rows] = st.log_valid[bi, ci]
        c.next_valid[rows], c.last_valid[rows] = valid_index(c.log_valid[rows])
        c.path_xy[rows] = self.paths.xy[bi, ci]
        c.path_s[rows] = self.paths.s[bi, ci]
        c.path_count[rows] = self.paths.count[bi, ci]
        self.controlled_paths = sim_agents.LoggedPaths(c.path_xy, c.path_s, c.path_count,
                                                       take(self.paths.desired_speed, self.ctrl))

    # ---- controlled-agent views -----------------------------------------------------------
    def ctrl_log_now(self) -> tuple[np.ndarray, np.ndarray]:
        """The controlled agents' logged position [B,A,2] and validity [B,A] at each scene's current step."""
        t = self.state.step[:, None]
        c, b, a = self.ctrl_log, self._scene_of_slot, self._slot_index
        return c.log_xy[b, a, t], c.log_valid[b, a, t]

    def ctrl_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Current simulated (xy [B,A,2], heading [B,A], speed [B,A]) of the controlled agents."""
        pose = self._now.get("ctrl_pose")
        if pose is None:
            self._fill_now()
            pose = self._now["ctrl_pose"]
        return pose

    def _progress_at(self, rows: np.ndarray) -> np.ndarray:
        xy, _, _ = self.ctrl_pose()
        c = self.ctrl_log
        progress = kernels.route_progress(xy, c.path_xy, c.path_s, c.path_count)
        return progress if rows.size == self.B else progress[rows]

    def cand_distance(self) -> tuple[np.ndarray, np.ndarray]:
        """Distance [B,A,C] from each controlled agent to its candidate segments and the closest point's fraction
        (the engine's own buffers, rewritten every step: copy what you keep)."""
        hit = self._now.get("cand_distance")
        if hit is None:
            xy, _, _ = self.ctrl_pose()
            c = self.candidates
            kernels.candidate_distance(xy, c.segment_fields, c.distance, c.fraction)
            hit = self._now["cand_distance"] = (c.distance, c.fraction)
        return hit

    def _refresh_candidates(self, force_rows: np.ndarray | None = None) -> None:
        """Recompute the nearest-segment candidates of agents that moved beyond the distance that keeps
        the P closest segments exact (half the gap between the P-th and the last candidate's distance)."""
        xy, _, _ = self.ctrl_pose()
        force = np.zeros((self.B, self.A), bool)
        if force_rows is not None:
            force[force_rows] = True
        p = min(self.cfg.max_road_segments, self.map.size)
        # Agents done in a multi-agent episode (not `active`) keep their candidates until their slot is reloaded.
        if kernels.refresh_candidates(xy, self.active, force, self.map.kernel_arrays(), IS_LANE, IS_ROAD_EDGE, p,
                                      self.candidates.kernel_arrays()):
            self._now.pop("cand_distance", None)

    # ---- stepping -----------------------------------------------------------------------
    def expert_action(self, target: str = "time") -> np.ndarray:
        """[B,A,action_dim] the expert's action from the current simulated state toward the log: `time` (the
        inverse-dynamics expert, to where the log is at the next steps: exact on the log, saturated half a metre off
        it) or `track` (a smooth tracker of the logged path at the logged speed, tracking_action; bicycle only)."""
        st = self.state
        xy, heading, speed = self.ctrl_pose()
        c = self.ctrl_log
        if target == "track":
            if not isinstance(self.dynamics, BicycleModel):
                raise ValueError("the tracking expert drives the bicycle model only")
            log_speed = st.log_speed[self._scene_of_slot, self.ctrl_track]  # [B,A,T]
            act = tracking_action(PoseArrays(xy, heading, speed), c.log_xy, log_speed, c.log_valid,
                                  (c.next_valid, c.last_valid), st.step, self.dynamics.limits)
            return np.where(self.active[..., None], act, 0.0).astype(np.float32)
        if target != "time":
            raise ValueError(f"expert target must be 'time' or 'track', got {target!r}")
        if isinstance(self.dynamics, BicycleModel):  # one kernel call (what expert_action does, bit for bit)
            out = np.empty((self.B, self.A, 2), np.float32)
            bicycle_expert_rows((xy, heading, speed), c.log_xy, (c.next_valid, c.last_valid), st.step,
                                self.active, self.dynamics.limits, _EXPERT_LOOKAHEAD, out)
            return out
        pose = AgentPose(xy[..., 0], xy[..., 1], heading, speed)
        act = expert_action(self.dynamics, pose, c.log_xy, c.log_heading, c.log_valid, st.step[:, None],
                            index=(c.next_valid, c.last_valid))
        return np.where(self.active[..., None], act, 0.0).astype(np.float32)

    def _sim_agents_next(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The next state [B,N,...] of every agent: its sim agent's where simulated, else the log's."""
        st = self.state
        kind = self.cfg.sim_agents
        log_next = sim_agents.log_replay(st)
        if kind == "constant_velocity":
            sim_next = sim_agents.constant_velocity(st)
        elif kind == "idm":
            sim_next, position, speed = sim_agents.idm_step(st, self.paths, self.idm.path_position, self.idm.speed)
            self.idm = IdmState(position, speed)
        else:  # predictor
            next_xy, has = self.predictor.sim_agent_targets(self)
            sim_next = sim_agents.follow_forecast(st, next_xy, has)
        use = st.simulated
        return tuple(np.where(use[..., None] if s.ndim == 3 else use, s, lg) for s, lg in zip(sim_next, log_next))

    def step(self, actions: np.ndarray, scenes: np.ndarray | None = None) -> dict[str, Any]:
        """Advance the `scenes` ([B] bool, default all) one step with actions [B,A,action_dim].

        Returns reward [B,A], terms {name: [B,A]}, terminated [B,A], truncated [B,A] and the step
        metrics; entries of scenes not stepped are zero / False.
        """
        st = self.state
        scenes = np.ones(self.B, bool) if scenes is None else np.asarray(scenes, bool)
        actions = np.asarray(actions, np.float64).reshape(self.B, self.A, self.action_dim)
        if not np.isfinite(actions).all():
            actions = np.nan_to_num(actions)
        cx, ch, cs = self.ctrl_pose()
        if isinstance(self.dynamics, BicycleModel):  # one kernel call (what BicycleModel.step does, bit for bit)
            nxt = (np.empty_like(cx), np.empty_like(ch), np.empty_like(cs))  # PoseArrays' layouts, plain tuples
            bicycle_step_rows((cx, ch, cs), np.ascontiguousarray(actions), tuple(self.dynamics.limits), nxt)
            new_xy, new_heading, new_speed = nxt
        else:
            new = self.dynamics.step(AgentPose(cx[..., 0], cx[..., 1], ch, cs), actions)
            new_xy, new_heading, new_speed = np.stack([new.x, new.y], -1), new.heading, new.speed
        moves = tuple(kernels.ControlledMoves(self.ctrl, self.ctrl_mask, self.active, new_xy, new_heading, new_speed))
        sim = tuple(kernels.Tracks(st.xy, st.heading, st.speed, st.valid))
        if self.cfg.sim_agents == "log":
            log = tuple(kernels.Tracks(st.log_xy, st.log_heading, st.log_speed, st.log_valid))
            kernels.advance_log(sim, log, st.agent_mask, st.step, st.last_step, scenes, moves)
        else:
            kernels.advance_to(sim, tuple(self._sim_agents_next()), st.agent_mask, st.step, st.last_step, scenes,
                               moves)
        prev_xy = cx
        self.tick += 1
        self._now = {}
        return self._evaluate(prev_xy, scenes)

    def _evaluate(self, prev_xy: np.ndarray, scenes: np.ndarray) -> dict[str, Any]:
        st, cfg = self.state, self.cfg
        self._refresh_candidates()
        xy, heading, speed = self.ctrl_pose()
        c = self.ctrl_log
        collided = kernels.collisions(xy, heading, c.size, self.ctrl, self.now("xy"), self.now("heading"), st.size,
                                      self.now("valid"))
        d, _ = self.cand_distance()
        cands = self.candidates
        off, lane_dist = kernels.offroad(xy, prev_xy, d, cands.kernel_arrays(), self.active, cfg.max_lane_distance,
                                         cl.EDGE_LANE_DISTANCE)
        active = self.active & scenes[:, None]
        prog = self._progress_at(np.arange(self.B))
        b, a = self.B, self.A
        values, flags = np.empty((6, b, a)), np.empty((5, b, a), bool)
        lim = _KINEMATIC_LIMITS
        kernels.step_measures(
            tuple(kernels.StepInputs(xy, prev_xy, active, prog, collided, off)),
            tuple(kernels.SimTracks(st.xy, st.heading, st.speed, st.step, st.dt)), self.ctrl_track,
            tuple(kernels.Episode(c.log_xy, c.log_valid, self.goal_xy, self.goal_given, self.progress, self.route_s0)),
            tuple(kernels.MeasureLimits(float(cfg.goal_radius), float(lim.max_accel * lim.slack),
                                        float(lim.max_curvature * lim.slack), float(lim.min_distance))),
            values, flags)
        near = self._near_collision(xy, heading, speed, collided) if self._reward_weights["ttc"] else None
        term_rows, reward = np.empty((len(REWARD_TERMS), b, a)), np.empty((b, a))
        kernels.reward_rows(values, flags, active, np.zeros((b, a), bool) if near is None else near, _TERM_CLIPS,
                            self._weight_row, term_rows, reward)
        terms = dict(zip(REWARD_TERMS, term_rows))
        step_metrics = {
            "collision": flags[0], "offroad": flags[1], "goal_reached": flags[2], "progress": values[0],
            "log_divergence": values[1], "infeasible": flags[3], "jerk": values[2], "accel": values[3],
            "curvature": values[4], "lane_distance": lane_dist,
        }
        self.metrics.update(step_metrics, active)
        self.step_metrics = step_metrics
        terminated = np.zeros_like(active)
        for name in cfg.terminate_on:
            terminated |= step_metrics["goal_reached" if name == "goal" else name]
        terminated &= active
        # A vehicle's episode ends with its own log (one that leaves the scene early, as at a roundabout exit, is
        # not driven on past where its log ends), or the scene's.
        truncated = (st.done[:, None] | (st.step[:, None] >= c.last_valid)) & active & ~terminated
        if self.predictor is not None:
            self.predictor.after_step(self)
        return {"reward": reward, "terms": terms, "terminated": terminated, "truncated": truncated,
                "metrics": step_metrics}

    def _near_collision(self, xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, collided: np.ndarray
                        ) -> np.ndarray:
        """[B,A] the ttc flag: not overlapping now, but overlapping another agent at one of TTC_SAMPLES seconds ahead
        with every agent going on at its current velocity (nuPlan's time-to-collision projection)."""
        st = self.state
        all_xy, all_heading, all_valid = self.now("xy"), self.now("heading"), self.now("valid")
        all_velocity = np.stack([np.cos(all_heading), np.sin(all_heading)], -1) * self.now("speed")[..., None]
        velocity = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]
        near = np.zeros(collided.shape, bool)
        for tau in TTC_SAMPLES:  # three horizons, each one batched kernel call over every scene and agent
            near |= kernels.collisions(xy + tau * velocity, heading, self.ctrl_log.size, self.ctrl,
                                       all_xy + tau * all_velocity, all_heading, st.size, all_valid)
        return near & ~collided

    def deactivate(self, mask: np.ndarray) -> None:
        """Remove controlled agents [B,A] from the scene (done in a multi-agent episode)."""
        mask = mask & self.active
        if not mask.any():
            return
        self.active &= ~mask
        bi, ai = np.nonzero(mask)
        st = self.state
        st.valid[bi, self.ctrl[bi, ai], st.step[bi]] = False
        self._now = {}
