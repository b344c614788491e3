"""Forecast arms: the `prediction` observation of a forecast-reading agent replaced before its policy sees it.

Each arm asks what the policy takes from the forecasts (`mpp bench agents --forecasts ...`):
- `intact`: the predictor's forecasts, unchanged.
- `zeros`: every prediction array zero, the mask off (embedding zero too): forecasts absent.
- `cv`: each of the K agents' constant-velocity extrapolation from its `agents` row, `(x + vx t, y + vy t)`
  at t = (i + 1) dt, in the same GMM format: all M modes equal to that path, probs one-hot on mode 0
  (one-hot as in `oracle`, so that the two arms differ in the path only), sigma_x = sigma_y =
  CV_SIGMA0 + CV_SIGMA_GROWTH * t (0.55 m at 0.1 s, 2 m at 3 s), rho 0; the mask and embedding kept.
- `shuffled`: the intact means, covariances and probs permuted between the valid (mask 1) slots of each
  row: a random cyclic derangement of them (each valid slot gets another valid slot's forecast where a
  row has >= 2), drawn from the arm's seeded generator; the mask and embedding kept.
- `oracle`: each agent's logged future (`log_xy` at steps step+1 .. step+H, into the controlled
  agent's frame) as one certain mode: mode 0 prob 1, the other modes copies with prob 0, sigma
  ORACLE_SIGMA, rho 0. Steps past the log's end (or after the agent's last valid logged step) hold its
  last valid point, a gap holds the point before it; agents with no valid logged step in the future are
  masked; the embedding kept. Under reactive sim agents (`idm`) the log is the agents' intended, not
  their actual, future (they react to the controlled vehicle), so the bound is not tight there.
The transforms are pure functions of the observation (and, for `oracle`, the engine's log).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

ARMS = ("intact", "zeros", "cv", "shuffled", "oracle")
CV_SIGMA0 = 0.5  # m, the cv arm's position sigma at t = 0
CV_SIGMA_GROWTH = 0.5  # m/s, its growth with the forecast time
ORACLE_SIGMA = 0.1  # m, the oracle arm's position sigma at every step
FORECAST_DT = 0.1  # s between forecast steps when the env does not say
# Columns of an `agents` observation row used by the cv arm.
AGENT_X, AGENT_Y, AGENT_VX, AGENT_VY = 0, 1, 4, 5


def parse_arms(text: str | Sequence[str]) -> tuple[str, ...]:
    """Arms from `intact,zeros,...` (or a sequence), `intact` first and always included, no repeats."""
    items = [t.strip() for t in (text.split(",") if isinstance(text, str) else text) if t.strip()]
    unknown = [t for t in items if t not in ARMS]
    if unknown:
        raise ValueError(f"unknown forecast arm(s) {', '.join(unknown)}; known: {', '.join(ARMS)}")
    return ("intact",) + tuple(dict.fromkeys(t for t in items if t != "intact"))


def arm_name(name: str, arm: str) -> str:
    """The report name of agent `name` under forecast arm `arm` (`intact` keeps the plain name)."""
    return name if arm == "intact" else f"{name}[{arm}]"


def _masked(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """float32 x with the slots of mask [B,K] off set to zero."""
    keep = mask.astype(bool).reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
    return np.where(keep, x, 0.0).astype(np.float32)


def zeros_forecasts(pred: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The `zeros` arm: every array zero (embedding and mask included)."""
    return {k: np.zeros_like(v) for k, v in pred.items()}


def _certain_mode(means: np.ndarray, sigma: np.ndarray, mask: np.ndarray, num_modes: int
                  ) -> dict[str, np.ndarray]:
    """One path per slot (means [B,K,H,2], sigma broadcast to [B,K,H]) as M equal modes, mode 0 certain."""
    b, k, h = means.shape[:3]
    m = np.broadcast_to(means[:, :, None], (b, k, num_modes, h, 2))
    s = np.broadcast_to(sigma, (b, k, h))[:, :, None]
    cov = np.broadcast_to(np.stack([s, s, np.zeros_like(s)], -1), (b, k, num_modes, h, 3))
    probs = np.zeros((b, k, num_modes), np.float32)
    probs[..., 0] = 1.0
    return {"means": _masked(m, mask), "covariances": _masked(cov, mask), "probs": _masked(probs, mask),
            "mask": mask.astype(np.int8)}


def cv_forecasts(pred: dict[str, np.ndarray], agents: np.ndarray, dt: np.ndarray | float = FORECAST_DT
                 ) -> dict[str, np.ndarray]:
    """The `cv` arm: constant-velocity paths of the `agents [B,K,F]` rows; `dt` [B] or a scalar (s)."""
    b, k, m, h = pred["means"].shape[:4]
    t = (np.arange(1, h + 1)[None] * np.broadcast_to(np.asarray(dt, np.float64), (b,))[:, None])[:, None]  # [B,1,H]
    a = np.asarray(agents, np.float64)
    means = np.stack([a[..., AGENT_X, None] + a[..., AGENT_VX, None] * t,
                      a[..., AGENT_Y, None] + a[..., AGENT_VY, None] * t], -1)  # [B,K,H,2]
    out = _certain_mode(means, CV_SIGMA0 + CV_SIGMA_GROWTH * t, pred["mask"], m)
    return {"embedding": pred["embedding"], **out}


def derangement(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Source slots [B,K]: slot j takes slot src[j]'s forecast; a random cyclic derangement of each row's
    valid slots (identity on invalid slots and on rows with fewer than two valid ones)."""
    valid = np.asarray(mask).astype(bool)
    b, k = valid.shape
    keys = np.where(valid, rng.random((b, k)), np.inf)
    order = np.argsort(keys, axis=1, kind="stable")  # valid slots first, in random order
    count = valid.sum(1, keepdims=True)  # [B,1]
    j = np.arange(k)[None]
    nxt = np.take_along_axis(order, np.where(j < count, (j + 1) % np.maximum(count, 1), j), 1)
    src = np.broadcast_to(np.arange(k), (b, k)).copy()
    np.put_along_axis(src, order, nxt, 1)
    return src


def shuffled_forecasts(pred: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The `shuffled` arm: means, covariances and probs moved between the valid slots (see `derangement`)."""
    src = derangement(pred["mask"], rng)
    rows = np.arange(src.shape[0])[:, None]
    return {"embedding": pred["embedding"], "mask": pred["mask"],
            **{key: pred[key][rows, src] for key in ("means", "covariances", "probs")}}


def logged_future(log_xy: np.ndarray, log_valid: np.ndarray, step: np.ndarray, idx: np.ndarray, horizon: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Logged positions [B,K,H,2] of agents idx [B,K] at steps step+1..step+H (held where invalid or past the
    log: the last valid point up to then, or the first valid one after a leading gap) and whether each
    agent has any valid logged step among them [B,K]."""
    t_count = log_xy.shape[2]
    steps = step[:, None] + np.arange(1, horizon + 1)[None]  # [B,H]
    inside = steps < t_count
    t = np.minimum(steps, t_count - 1)
    rows = np.arange(log_xy.shape[0])[:, None, None]
    xy = log_xy[rows, idx[..., None], t[:, None]]  # [B,K,H,2]
    ok = log_valid[rows, idx[..., None], t[:, None]] & inside[:, None]  # [B,K,H]
    h = np.arange(horizon)
    last = np.maximum.accumulate(np.where(ok, h, -1), axis=-1)  # the last valid step up to each one
    first = np.argmax(ok, axis=-1)[..., None]  # leading gaps take the first valid step
    pick = np.where(last >= 0, last, first)
    return np.take_along_axis(xy, pick[..., None], 2), ok.any(-1)


def oracle_forecasts(pred: dict[str, np.ndarray], engine: Any) -> dict[str, np.ndarray]:
    """The `oracle` arm: the logged future of the K agents of the observation (the engine's nearest agents)."""
    from mpp_env.envs.batch import to_frame
    from mpp_env.envs.observation import nearest_agents

    b, k, m, h = pred["means"].shape[:4]
    idx, near = nearest_agents(engine, k)  # [B,A,K]: the rows of `agents` and of the forecasts
    st = engine.state
    future, has = logged_future(st.log_xy, st.log_valid, st.step, idx[:, 0], h)
    xy, heading, _ = engine.ctrl_pose()
    means = to_frame(future[:, None], xy[:, :1], heading[:, :1])[:, 0]  # into the controlled agent's frame
    mask = near[:, 0] & has
    return {"embedding": pred["embedding"], **_certain_mode(means, np.full((b, k, h), ORACLE_SIGMA), mask, m)}


def replace_forecasts(arm: str, obs: dict[str, Any], env: Any, rng: np.random.Generator) -> dict[str, Any]:
    """`obs` (a batched observation, [num_envs, ...]) with its `prediction` replaced by arm `arm`'s; a new
    dict (the env's arrays are not written to); `intact` returns obs itself."""
    if arm == "intact":
        return obs
    pred = obs["prediction"]
    if arm == "zeros":
        new = zeros_forecasts(pred)
    elif arm == "cv":
        dt = getattr(getattr(env.engine, "state", None), "dt", FORECAST_DT)
        new = cv_forecasts(pred, obs["agents"], dt)
    elif arm == "shuffled":
        new = shuffled_forecasts(pred, rng)
    elif arm == "oracle":
        new = oracle_forecasts(pred, env.engine)
    else:
        raise ValueError(f"unknown forecast arm {arm!r}; known: {', '.join(ARMS)}")
    return {**obs, "prediction": new}


class ForecastArmController:
    """A controller that drives `base` on observations whose forecasts arm `arm` replaced (seeded for `shuffled`)."""

    def __init__(self, base: Any, arm: str, seed: int = 0):
        if arm not in ARMS:
            raise ValueError(f"unknown forecast arm {arm!r}; known: {', '.join(ARMS)}")
        self.base, self.arm, self.rng = base, arm, np.random.default_rng(seed)

    def __call__(self, env: Any, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        return self.base(env, replace_forecasts(self.arm, obs, env, self.rng), info)


class ActionDeltaProbe:
    """Open-loop forecast use on the intact episode's states: per arm, the summed |a_arm - a_intact| per action
    dimension over the alive steps, from one extra forward of the policy per arm and step."""

    def __init__(self, base: Any, arms: Sequence[str], seed: int = 0):
        self.base = base
        self.arms = tuple(a for a in arms if a != "intact")
        self.rng = np.random.default_rng(seed)
        self.sums: dict[str, np.ndarray] = {}
        self.count = 0  # alive (scene, step) states seen

    def __call__(self, env: Any, obs: dict[str, Any], info: dict[str, Any], action: np.ndarray,
                 alive: np.ndarray) -> None:
        if not alive.any():
            return
        self.count += int(alive.sum())
        for arm in self.arms:
            other = self.base(env, replace_forecasts(arm, obs, env, self.rng), info)
            delta = np.abs(np.asarray(other, np.float64) - np.asarray(action, np.float64))[alive].sum(0)
            self.sums[arm] = self.sums.get(arm, 0.0) + delta

    def result(self) -> dict[str, dict[str, Any]]:
        """{arm: {"action_delta": mean over dims and states, "action_delta_per_dim": [...], "states": n}}."""
        out = {}
        for arm in self.arms:
            per_dim = np.asarray(self.sums.get(arm, 0.0)) / max(self.count, 1)
            out[arm] = {"action_delta": float(np.mean(per_dim)),
                        "action_delta_per_dim": np.atleast_1d(per_dim).tolist(), "states": self.count}
        return out
