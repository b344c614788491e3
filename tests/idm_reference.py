"""The numpy passes the IDM leader-search kernels replaced, kept as their reference (tests/test_sim_agents.py holds
`idm_leaders` and `path_position` to them bit for bit): the leader projection and the conflict search as
whole-array passes over [F,M,K] and [F,M,K+1,K], and the path lookup counting every path point."""

from __future__ import annotations

from typing import Any
from unittest import mock

import numpy as np
from numba import njit

from mpp_env.sim import agents
from mpp_env.sim.agents import LoggedPaths


def projection(f_path: np.ndarray, c_xy: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """agents.kernel_projection as numpy passes."""
    a, b = f_path[:, None, :-1], f_path[:, None, 1:]  # [F,1,K,2]
    ab = b - a
    rel = c_xy[:, :, None] - a  # [F,M,K,2]
    t_raw = (rel * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip(t_raw, 0.0, 1.0)
    lateral = np.linalg.norm(rel - t[..., None] * ab, axis=-1)
    lateral = np.where((np.arange(ab.shape[2]) == 0) & (t_raw < 0), np.inf, lateral)  # behind the follower
    k = np.argmin(lateral, -1)  # [F,M]
    lat = np.take_along_axis(lateral, k[..., None], -1)[..., 0]
    along = d[k] + np.take_along_axis(t, k[..., None], -1)[..., 0] * (d[1] - d[0])
    return k, lat, along


def conflicts(path32: np.ndarray, fb: np.ndarray, fi: np.ndarray, cand: np.ndarray, reach2: np.ndarray,
              d: np.ndarray, half_len: np.ndarray, cand_ok: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """agents.kernel_conflicts as one [F,M,K+1,K] float32 pass."""
    samples = path32.shape[2] - 1
    c_path = path32[fb[:, None], cand][:, :, 1:]  # [F,M,K,2]
    diff = path32[fb, fi][:, None, :, None] - c_path[:, :, None]
    dist2 = np.einsum("...d,...d->...", diff, diff)  # [F,M,K+1,K]
    hit = dist2 < reach2[..., None, None]
    hit_now = hit[:, :, 0].any(-1)
    hit &= (d[:, None] > half_len[:, None, None, None]) & cand_ok[..., None, None]  # ahead of the follower's front
    flat = hit.reshape(hit.shape[:2] + (-1,))
    first = np.argmax(flat, -1)  # row-major: the follower's nearest conflict, then the candidate's
    return first // samples, first % samples + 1, flat.any(-1), hit_now


def idm_leaders(*args: Any) -> tuple[np.ndarray, np.ndarray]:
    """agents.idm_leaders with its two searches swapped for the numpy passes (the rest of its body as it is)."""
    with mock.patch.object(agents, "kernel_projection", projection), mock.patch.object(agents, "kernel_conflicts",
                                                                                         conflicts):
        return agents.idm_leaders(*args)


def path_position(paths: LoggedPaths, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """agents.path_position with its lookup swapped for the linear-count kernel below."""
    with mock.patch.object(agents, "path_position_into", path_position_into):
        return agents.path_position(paths, s)


@njit(cache=True)
def path_position_into(path_xy: np.ndarray, path_s: np.ndarray, s: np.ndarray, out_xy: np.ndarray,
                   out_heading: np.ndarray) -> None:
    """The path piece holding each s found by counting every path point at or before it (linear)."""
    t = path_s.shape[-1]
    for b in range(s.shape[0]):
        for n in range(s.shape[1]):
            for k in range(s.shape[2]):
                sk = s[b, n, k]
                count = 0
                for m in range(t):
                    if path_s[b, n, m] <= sk:
                        count += 1
                agents.point_on_path(path_xy, path_s, b, n, k, sk, count, out_xy, out_heading)
