"""SceneBatch: the engine under every MPPReplay env: B scenes x A controlled agents stepped as arrays.

It owns the SimState, per-scene maps, sim agents, dynamics, closed-loop metrics, rewards and the
forecasts; the Gymnasium, vector and PettingZoo envs only translate its `[B, A, ...]` arrays.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpp_env.data.enums import IS_LANE, IS_ROAD_EDGE, ObjectType
from mpp_env.data.scenario import Scenario, ScenarioError
from mpp_env.envs.config import EnvConfig
from mpp_env.envs.road import SceneMap, put_padded, scene_map
from mpp_env.metrics import closed_loop as cl
from mpp_env.sim import agents as sim_agents
from mpp_env.sim.arrays import gather
from mpp_env.sim.dynamics import AgentPose, expert_action, make_dynamics, valid_index
from mpp_env.sim.state import SimState, advance, put_scene, single_scene, stack_scenes

# Per-scenario caches: 256 holds the whole default dataset (240 scenes, about 0.5 MB each prepared);
# a WOMD-sized map is ~1.5 MB.
_MAP_CACHE_SIZE = 256
_PREPARED_CACHE_SIZE = 256
TIE_BREAK = 1e-9  # metres per index: breaks exact distance ties deterministically
_LAST_FOUR = np.arange(-3, 1)
_SEG_FIELDS = ("ax", "ay", "abx", "aby", "ab2")
_TERM_ORDER = ("progress", "collision", "offroad", "log_divergence", "comfort", "goal")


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


def rotate_vectors(v: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Vectors [B,A,...,2] rotated by -heading [B,A] (into the frames)."""
    extra = v.ndim - heading.ndim - 1
    c = np.cos(heading).reshape(heading.shape + (1,) * extra)
    s = np.sin(heading).reshape(heading.shape + (1,) * extra)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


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
        b, a = num_scenes, num_controlled
        self.ctrl = np.full((b, a), -1, np.int64)
        self.ctrl_mask = np.zeros((b, a), bool)
        self.active = np.zeros((b, a), bool)
        self.goal_xy = np.zeros((b, a, 2))
        self.route_s0 = np.zeros((b, a))
        self.route_len = np.ones((b, a))
        self._route_total = np.zeros((b, a))
        self.progress = np.zeros((b, a))
        self.goal_given = np.zeros((b, a), bool)
        self.metrics = cl.EpisodeMetrics((b, a))
        self._reward_weights = np.array([cfg.reward_weights[k] for k in _TERM_ORDER], np.float64)[:, None, None]
        self.step_metrics: dict[str, np.ndarray] = {}
        c = cfg.road_candidates
        self.cand = np.zeros((b, a, c), np.int64)
        self.cand_mask = np.zeros((b, a, c), bool)
        self.cand_center = np.zeros((b, a, 2))
        self.cand_reach = np.full((b, a), -1.0)
        # The candidates' end points and types, gathered when the candidates change (not per step).
        self.cand_a = np.zeros((b, a, c, 2))
        self.cand_b = np.zeros((b, a, c, 2))
        self.cand_type = np.zeros((b, a, c), np.int64)
        self.cand_lane = np.zeros((b, a, c), bool)
        self.cand_edge = np.zeros((b, a, c), bool)
        self._arange_a = np.arange(a)[None]
        self.bsel1 = np.arange(b)  # [B] scene index
        self.bidx3 = np.arange(b)[:, None, None]  # [B,1,1] scene index beside [B,A,K] agent indices
        self._seg = cl.segments(self.cand_a, self.cand_b)
        # Map and signal arrays, padded along their segment / signal axes; grown on demand.
        self.seg_a = np.zeros((b, 1, 2))
        self.seg_b = np.zeros((b, 1, 2))
        self.seg_type = np.zeros((b, 1), np.int64)
        self.seg_mask = np.zeros((b, 1), bool)
        self.map_seg = np.ones((b, 5, 1))
        self.sig_xy = np.zeros((b, 1, 2))
        self.sig_group = np.zeros((b, 1, 1), np.int64)
        self.sig_valid = np.zeros((b, 1, 1), bool)
        self.paths: sim_agents.LoggedPaths | None = None
        self.idm_s = self.idm_speed = None
        self._now: dict[str, np.ndarray] = {}
        # Per-episode constants of the controlled agents (their log, size, route, valid-step index), kept
        # [B,A,...] and refreshed per loaded slot: the hot paths index these instead of gathering per step.
        self._bsel = np.arange(b)[:, None]  # [B,1] scene index beside ctrl's [B,A]
        self._csel = np.zeros((b, a), np.int64)  # ctrl with empty slots reading agent 0 (as `take` does)
        self._c: dict[str, np.ndarray] = {}
        self.route: cl.Route | None = None  # the controlled agents' logged routes, prepared for projections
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
            arr = self._now[name] = self.state.at(name)
        return arr

    # ---- loading ------------------------------------------------------------------------
    def _scene_map(self, sc: Scenario) -> SceneMap:
        key = f"{sc.scenario_id}/{sc.num_map_points}/{sc.num_polylines}"
        m = self._maps.get(key)
        if m is None:
            if len(self._maps) >= _MAP_CACHE_SIZE:
                self._maps.pop(next(iter(self._maps)))
            m = self._maps[key] = scene_map(sc)
        return m

    @staticmethod
    def _prepared_key(sc: Scenario, ctrl: np.ndarray) -> tuple:
        return (sc.scenario_id, sc.num_tracks, sc.num_steps, tuple(int(c) for c in ctrl))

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
                seg = cl.segments(self.cand_a[b], self.cand_b[b])  # what the map's prepared segments hold
                for name in _SEG_FIELDS:
                    getattr(self._seg, name)[b] = getattr(seg, name)
        self._now.pop("candidates", None)
        self._now.pop("cand_distance", None)
        self.route_len[rows] = np.maximum(self._route_total[rows] - self.route_s0[rows], 1e-3)
        self.progress[rows] = self.route_s0[rows]
        self.metrics.reset(rows, self.route_len)
        if self.predictor is not None:
            self.predictor.reset_slots(self, slots, cacheable, new_episode)

    def _start_arrays(self) -> tuple[np.ndarray, ...]:
        """The [B,...] arrays a cached episode start restores: candidates (with their gathered segments), route s0."""
        return (self.cand, self.cand_mask, self.cand_center, self.cand_reach, self.route_s0, self.cand_a, self.cand_b,
                self.cand_type, self.cand_lane, self.cand_edge)

    def _load_paths(self, slots: list[int], paths: list[tuple[np.ndarray, ...]]) -> None:
        """Logged paths (for routes and IDM) and IDM state of the loaded slots, kept at the state's padding."""
        st = self.state
        n, t = st.num_agents, st.num_steps
        if self.paths is None:
            self.paths = sim_agents.LoggedPaths(np.zeros((self.B, n, t, 2)), np.zeros((self.B, n, t)),
                                                np.zeros((self.B, n), np.int64), np.zeros((self.B, n)))
            self.idm_s, self.idm_speed = np.zeros((self.B, n)), np.zeros((self.B, n))
        elif self.paths.s.shape[1:] != (n, t):
            p = self.paths
            self.paths = sim_agents.LoggedPaths(_grow(p.xy, (n, t, 2)), _grow(p.s, (n, t)), _grow(p.count, (n,)),
                                                _grow(p.desired_speed, (n,)))
            self.idm_s, self.idm_speed = _grow(self.idm_s, (n,)), _grow(self.idm_speed, (n,))
        targets = (self.paths.xy, self.paths.s, self.paths.count, self.paths.desired_speed, self.idm_s,
                   self.idm_speed)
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
        m = self._scene_map(sc)
        self.seg_a = put_padded(self.seg_a, b, m.seg_a)
        self.seg_b = put_padded(self.seg_b, b, m.seg_b)
        self.seg_type = put_padded(self.seg_type, b, m.seg_type)
        self.seg_mask = put_padded(self.seg_mask, b, np.ones(len(m.seg_type), bool))
        # The map's segments prepared for the candidate search (padding: a zero-length segment at the origin).
        # [B,5,S]: ax, ay, abx, aby, ab2 (cl.Segments' fields) packed, so that a refresh copies one row block.
        self.map_seg = put_padded(self.map_seg, b, m.prepared, (1,))
        np.maximum(self.map_seg[:, 4], 1e-12, out=self.map_seg[:, 4])  # padding (also grown into other rows)
        self.sig_xy = put_padded(self.sig_xy, b, m.signal_xy)
        self.sig_group = put_padded(self.sig_group, b, m.signal_group, (0, 1))
        self.sig_valid = put_padded(self.sig_valid, b, m.signal_valid, (0, 1))
        self.ctrl[b] = -1
        self.ctrl[b, : len(ctrl)] = ctrl
        self.ctrl_mask[b] = self.ctrl[b] >= 0
        self.active[b] = self.ctrl_mask[b]
        idx = self.ctrl[b : b + 1]
        valid = take(st.log_valid[b : b + 1], idx)[0]  # [A,T]
        last = np.where(valid.any(-1), st.num_steps - 1 - np.argmax(valid[:, ::-1], -1), 0)
        self.goal_xy[b] = take(st.log_xy[b : b + 1], idx)[0][np.arange(self.A), last]
        s_total = gather(take(self.paths.s[b : b + 1], idx)[0],
                                     np.maximum(take(self.paths.count[b : b + 1], idx)[0] - 1, 0)[:, None], -1)[:, 0]
        self._route_total[b] = s_total
        self.goal_given[b] = False
        for value in self.step_metrics.values():  # a new episode has no step metrics yet (others keep theirs)
            value[b] = 0

    def _load_controlled(self, rows: np.ndarray) -> None:
        """The per-episode constants of the controlled agents of `rows` (all rows when the padding changed)."""
        st = self.state
        self._csel = np.maximum(self.ctrl, 0)
        t = st.num_steps
        c = self._c
        if not c or c["log_valid"].shape[2] != t:
            b, a = self.B, self.A
            c.clear()
            c.update(size=np.zeros((b, a, 2)), log_xy=np.zeros((b, a, t, 2)), log_heading=np.zeros((b, a, t)),
                     log_valid=np.zeros((b, a, t), bool), next_valid=np.zeros((b, a, t), np.int64),
                     last_valid=np.zeros((b, a), np.int64), path_xy=np.zeros((b, a, t, 2)),
                     path_s=np.zeros((b, a, t)), path_count=np.zeros((b, a), np.int64))
            rows = np.arange(self.B)
        bi, ci = rows[:, None], self._csel[rows]
        for name in ("size", "log_xy", "log_heading", "log_valid"):
            c[name][rows] = getattr(st, name)[bi, ci]
        c["next_valid"][rows], c["last_valid"][rows] = valid_index(c["log_valid"][rows])
        c["path_xy"][rows] = self.paths.xy[bi, ci]
        c["path_s"][rows] = self.paths.s[bi, ci]
        c["path_count"][rows] = self.paths.count[bi, ci]
        self.route = cl.Route.of(c["path_xy"], c["path_s"], c["path_count"])
        self.controlled_paths = sim_agents.LoggedPaths(c["path_xy"], c["path_s"], c["path_count"],
                                                       take(self.paths.desired_speed, self.ctrl))
        self.route_total = gather(c["path_s"], np.maximum(c["path_count"] - 1, 0)[..., None], -1)

    def _gather_candidates(self, rows_b: np.ndarray, rows_a: np.ndarray) -> None:
        """End points, types and prepared segments of the candidates of the controlled agents (rows_b, rows_a)."""
        idx = self.cand[rows_b, rows_a]
        bi = rows_b[:, None]
        a, b = self.seg_a[bi, idx], self.seg_b[bi, idx]
        self.cand_a[rows_b, rows_a], self.cand_b[rows_b, rows_a] = a, b
        types = self.seg_type[bi, idx]
        self.cand_type[rows_b, rows_a] = types
        self.cand_lane[rows_b, rows_a] = IS_LANE[types]
        self.cand_edge[rows_b, rows_a] = IS_ROAD_EDGE[types]
        fields = self.map_seg[bi, :, idx]  # [R,C,5]
        for i, name in enumerate(_SEG_FIELDS):
            getattr(self._seg, name)[rows_b, rows_a] = fields[..., i]
        self._now.pop("candidates", None)
        self._now.pop("cand_distance", None)

    # ---- controlled-agent views -----------------------------------------------------------
    def ctrl_at(self, name: str, offset: int = 0) -> np.ndarray:
        """State field `name` of the controlled agents at each scene's step + offset (clipped) [B,A,...]."""
        arr = getattr(self.state, name)
        t = np.minimum(np.maximum(self.state.step + offset, 0), arr.shape[2] - 1)
        return arr[self._bsel, self._csel, t[:, None]]

    def ctrl_constant(self, name: str) -> np.ndarray:
        """A per-episode constant of the controlled agents [B,A,...]: size, log_xy, log_heading, log_valid, ...;
        a view of the engine's own array (do not write to it)."""
        return self._c[name]

    def ctrl_log_now(self) -> tuple[np.ndarray, np.ndarray]:
        """The controlled agents' logged position [B,A,2] and validity [B,A] at each scene's current step."""
        t = self.state.step[:, None]
        return self._c["log_xy"][self._bsel, self._arange_a, t], self._c["log_valid"][self._bsel, self._arange_a, t]

    def ctrl_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Current simulated (xy [B,A,2], heading [B,A], speed [B,A]) of the controlled agents."""
        pose = self._now.get("ctrl_pose")
        if pose is None:
            pose = self._now["ctrl_pose"] = (self.ctrl_at("xy"), self.ctrl_at("heading"), self.ctrl_at("speed"))
        return pose

    def _progress_at(self, rows: np.ndarray) -> np.ndarray:
        xy, _, _ = self.ctrl_pose()
        if rows.size == self.B:
            return cl.progress_on_route(xy, self.route)
        return cl.route_progress(xy[rows], self.controlled_paths.xy[rows], self.controlled_paths.s[rows],
                                 self.controlled_paths.count[rows])

    def cand_distance(self) -> tuple[np.ndarray, np.ndarray]:
        """Distance [B,A,C] from each controlled agent to its candidate segments and the closest point's fraction."""
        hit = self._now.get("cand_distance")
        if hit is None:
            xy, _, _ = self.ctrl_pose()
            hit = self._now["cand_distance"] = cl.distance_to_segments(xy[:, :, None], self._seg)
        return hit

    def _refresh_candidates(self, force_rows: np.ndarray | None = None) -> None:
        """Recompute the nearest-segment candidates of agents that moved beyond the distance that keeps
        the P closest segments exact (half the gap between the P-th and the last candidate's distance)."""
        xy, _, _ = self.ctrl_pose()
        moved = np.linalg.norm(xy - self.cand_center, axis=-1)
        need = moved > self.cand_reach
        if force_rows is not None:
            need[force_rows] = True
        rows_b, rows_a = np.nonzero(need & self.ctrl_mask | (need & (self.cand_reach < 0)))
        if rows_b.size == 0:
            return
        pos = xy[rows_b, rows_a]
        ms = self.map_seg[rows_b]
        d, _ = cl.distance_to_segments(pos[:, None], cl.Segments(*(ms[:, i] for i in range(5))))
        s_count = d.shape[1]
        # A tiny index-ordered offset makes every distance unique (shared polyline vertices tie exactly),
        # so the selection does not depend on the padding or on argpartition's internals.
        d = np.where(self.seg_mask[rows_b], d + TIE_BREAK * np.arange(s_count), np.inf)
        c = self.cfg.road_candidates
        p = min(self.cfg.max_road_segments, s_count)
        if s_count > c:
            pick = np.argpartition(d, c - 1, axis=1)[:, :c]
            dp = gather(d, pick, 1)
            r_p = np.partition(dp, p - 1, axis=1)[:, p - 1]
            mask = np.isfinite(dp)
            r_c = np.where(mask, dp, -np.inf).max(1)
            # Every real segment is a candidate when some picks are padding: exact wherever it moves.
            with np.errstate(invalid="ignore"):
                gap = np.nan_to_num(r_c - np.where(np.isfinite(r_p), r_p, r_c), nan=0.0, posinf=0.0, neginf=0.0)
            reach = np.where(mask.all(1), 0.5 * np.maximum(gap, 0.0), np.inf)
        else:
            pick = np.broadcast_to(np.arange(s_count), (rows_b.size, s_count))
            mask = np.isfinite(gather(d, pick, 1))
            pick = np.pad(pick, ((0, 0), (0, c - s_count)))
            mask = np.pad(mask, ((0, 0), (0, c - s_count)))
            reach = np.full(rows_b.size, np.inf)
        self.cand[rows_b, rows_a] = pick
        self.cand_mask[rows_b, rows_a] = mask
        self.cand_center[rows_b, rows_a] = pos
        self.cand_reach[rows_b, rows_a] = reach
        self._gather_candidates(rows_b, rows_a)

    def candidate_segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Candidate segments of each controlled agent: a, b [B,A,C,2], type [B,A,C], mask [B,A,C]."""
        hit = self._now.get("candidates")
        if hit is None:
            hit = self._now["candidates"] = (self.cand_a, self.cand_b, self.cand_type,
                                             self.cand_mask & self.ctrl_mask[..., None])
        return hit

    # ---- stepping -----------------------------------------------------------------------
    def expert_action(self) -> np.ndarray:
        """[B,A,action_dim] the expert's action from the current simulated state toward the log."""
        st = self.state
        xy, heading, speed = self.ctrl_pose()
        pose = AgentPose(xy[..., 0], xy[..., 1], heading, speed)
        c = self._c
        act = expert_action(self.dynamics, pose, c["log_xy"], c["log_heading"], c["log_valid"], st.step[:, None],
                            index=(c["next_valid"], c["last_valid"]))
        return np.where(self.active[..., None], act, 0.0).astype(np.float32)

    def _sim_agents_next(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        st = self.state
        kind = self.cfg.sim_agents
        log_next = sim_agents.log_replay(st)
        if kind == "log":
            return log_next
        if kind == "constant_velocity":
            sim_next = sim_agents.constant_velocity(st)
        elif kind == "idm":
            sim_next, self.idm_s, self.idm_speed = sim_agents.idm_step(st, self.paths, self.idm_s, self.idm_speed)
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
        actions = np.nan_to_num(np.asarray(actions, np.float64).reshape(self.B, self.A, self.action_dim))
        xy, heading, speed, valid = self._sim_agents_next()
        xy, heading, speed, valid = xy.copy(), heading.copy(), speed.copy(), valid.copy()
        cx, ch, cs = self.ctrl_pose()
        new = self.dynamics.step(AgentPose(cx[..., 0], cx[..., 1], ch, cs), actions)
        bi, ai = np.nonzero(self.ctrl_mask)
        ci = self.ctrl[bi, ai]
        xy[bi, ci] = new.xy[bi, ai]
        heading[bi, ci] = new.heading[bi, ai]
        speed[bi, ci] = new.speed[bi, ai]
        valid[bi, ci] = self.active[bi, ai]
        prev_xy = cx
        advance(st, xy, heading, speed, valid, scenes)
        self.tick += 1
        self._now = {}
        return self._evaluate(prev_xy, scenes)

    def _evaluate(self, prev_xy: np.ndarray, scenes: np.ndarray) -> dict[str, Any]:
        st, cfg = self.state, self.cfg
        self._refresh_candidates()
        xy, heading, speed = self.ctrl_pose()
        c = self._c
        collided, _ = cl.collisions(xy, heading, c["size"], self.ctrl, self.now("xy"), self.now("heading"), st.size,
                                    self.now("valid"))
        a, b, _, mask = self.candidate_segments()
        d, _ = self.cand_distance()
        crossed = (cl.segments_intersect(prev_xy[:, :, None], xy[:, :, None], a, b) & mask & self.cand_edge).any(-1)
        off, lane_dist = cl.offroad_from(d, mask & self.cand_lane, crossed, cfg.max_lane_distance)
        active = self.active & scenes[:, None]
        prog = self._progress_at(np.arange(self.B))
        progress_delta = np.where(active, prog - self.progress, 0.0)
        self.progress = np.where(active, prog, self.progress)
        divergence = cl.log_divergence(xy, *self.ctrl_log_now())
        # The last four simulated steps of each controlled agent, for acceleration, curvature and jerk.
        t_idx = np.minimum(np.maximum(st.step[:, None, None] + _LAST_FOUR, 0), st.num_steps - 1)  # [B,1,4]
        ci = self._csel[..., None]
        bi = self._bsel[..., None]
        accel, curvature, jerk = cl.kinematics(st.xy[bi, ci, t_idx], st.heading[bi, ci, t_idx],
                                               st.speed[bi, ci, t_idx], st.dt)
        dx, dy = xy[..., 0] - prev_xy[..., 0], xy[..., 1] - prev_xy[..., 1]
        step_dist = np.sqrt(dx * dx + dy * dy)
        infeasible = cl.infeasible(accel, curvature, step_dist)
        at_goal = cl.goal_reached(xy, self.goal_xy, cfg.goal_radius)
        goal_now = at_goal & ~self.goal_given & active
        self.goal_given |= goal_now
        step_metrics = {
            "collision": collided & active, "offroad": off & active, "goal_reached": at_goal & active,
            "progress": prog - self.route_s0, "log_divergence": divergence, "infeasible": infeasible,
            "jerk": jerk, "accel": accel, "curvature": curvature, "lane_distance": lane_dist,
        }
        self.metrics.update(step_metrics, active)
        self.step_metrics = step_metrics
        # The terms stacked [6,B,A] (a view per name): clipped, so NaN is the only non-finite value left.
        stacked = np.stack([np.minimum(np.maximum(progress_delta, -10.0), 10.0), step_metrics["collision"],
                            step_metrics["offroad"], np.minimum(np.maximum(divergence, 0.0), 100.0),
                            np.minimum(np.abs(jerk), 50.0), goal_now]).astype(np.float64)
        stacked = np.where(active & ~np.isnan(stacked), stacked, 0.0)
        terms = dict(zip(_TERM_ORDER, stacked))
        reward = (self._reward_weights * stacked).sum(0)
        terminated = np.zeros_like(active)
        for name in cfg.terminate_on:
            terminated |= step_metrics["goal_reached" if name == "goal" else name]
        terminated &= active
        truncated = np.broadcast_to(st.done[:, None], active.shape) & active & ~terminated
        if self.predictor is not None:
            self.predictor.after_step(self)
        return {"reward": reward, "terms": terms, "terminated": terminated, "truncated": truncated,
                "metrics": step_metrics}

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
