"""The funnel's passive centring ([thesis] 6.3): balls dropped into the still, upright funnel.

    python -m envs.centring [results/centring.json]   # the resting positions and their spread

The arm holds a pose where the funnel axis is vertical; a ball is dropped from `height` above
the funnel's ball site at several horizontal offsets from the axis, and settles; the spread of
the resting positions (max distance between any two) measures how well the cone centres a ball.
"""

from __future__ import annotations

import json

import mujoco
import numpy as np
from scipy.optimize import brentq

from envs.config import ModelConfig
from envs.model import Indices, build_model


def upright_pose(model: mujoco.MjModel, q0: float = 0.0, q1: float = 1.1) -> np.ndarray:
    """Joint positions (q0, q1, 0, q3) at which the funnel axis points straight up."""
    ix = Indices(model)
    data = mujoco.MjData(model)

    def tilt(q3: float) -> float:
        data.qpos[ix.arm_qpos] = (q0, q1, 0.0, q3)
        mujoco.mj_kinematics(model, data)
        axis = data.site_xmat[ix.funnel_site].reshape(3, 3)[:, 2]
        horizontal = np.array([np.cos(q0 + np.pi / 2), np.sin(q0 + np.pi / 2), 0.0])  # arm plane
        return float(axis @ horizontal)

    grid = np.linspace(-0.9, 3.1, 81)
    vals = [tilt(q) for q in grid]
    for a, b, fa, fb in zip(grid[:-1], grid[1:], vals[:-1], vals[1:]):
        if fa * fb < 0:
            q3 = brentq(tilt, a, b, xtol=1e-12)
            data.qpos[ix.arm_qpos] = (q0, q1, 0.0, q3)
            mujoco.mj_kinematics(model, data)
            if data.site_xmat[ix.funnel_site].reshape(3, 3)[2, 2] > 0.99:
                return np.array([q0, q1, 0.0, q3])
    raise RuntimeError("no upright funnel pose found")


def drop_test(offsets_mm=(0.0, 10.0, 20.0, 30.0, 40.0), directions=4, height: float = 0.3,
              settle_s: float = 2.0, model_cfg: ModelConfig | None = None) -> dict:
    """Rest positions (funnel frame, mm) of a ball dropped at each offset and direction."""
    cfg = model_cfg or ModelConfig()
    model = build_model(cfg)
    ix = Indices(model)
    q = upright_pose(model)
    data = mujoco.MjData(model)
    rests, starts = [], []
    for r in offsets_mm:
        for k in range(directions if r > 0 else 1):
            a = 2 * np.pi * k / directions
            mujoco.mj_resetData(model, data)
            data.qpos[ix.arm_qpos] = q
            data.ctrl[:4] = q
            mujoco.mj_forward(model, data)
            site = data.site_xpos[ix.funnel_site].copy()
            mat = data.site_xmat[ix.funnel_site].reshape(3, 3).copy()
            b1, b2 = ix.ball_qpos
            start = site + mat @ np.array([r * 1e-3 * np.cos(a), r * 1e-3 * np.sin(a), height])
            data.qpos[b1:b1 + 3] = start
            data.qpos[b1 + 3:b1 + 7] = (1, 0, 0, 0)
            data.qpos[b2:b2 + 3] = (0.0, 2.0, 0.2)  # the other ball out of the way
            for _ in range(int(settle_s / model.opt.timestep)):
                mujoco.mj_step(model, data)
            rel = data.site_xmat[ix.funnel_site].reshape(3, 3).T @ (data.qpos[b1:b1 + 3] - data.site_xpos[ix.funnel_site])
            speed = float(np.linalg.norm(data.qvel[ix.ball_qvel[0]:ix.ball_qvel[0] + 3]))
            rests.append((rel * 1e3).tolist() + [speed])
            starts.append([r, float(np.degrees(a))])
    R = np.array(rests)[:, :3]
    spread = max(float(np.linalg.norm(a - b)) for a in R for b in R)
    return {"pose": q.tolist(), "height_m": height, "settle_s": settle_s, "starts_mm_deg": starts,
            "rest_mm_funnel_frame": R.tolist(), "rest_speed_m_s": [x[3] for x in rests],
            "spread_mm": spread, "mean_rest_mm": R.mean(axis=0).tolist(),
            "ball_site_height_mm": cfg.funnel.ball_site_height * 1e3}


def _ball_contacts(model: mujoco.MjModel, data: mujoco.MjData, ball_geom: int) -> int:
    return sum(1 for i in range(data.ncon) if ball_geom in (data.contact[i].geom1, data.contact[i].geom2))


def _place_idle(model, data, ix, q) -> None:
    """Arm held at q by its controller, ball 2 resting on the floor far from everything."""
    mujoco.mj_resetData(model, data)
    data.qpos[ix.arm_qpos] = q
    data.ctrl[:4] = q
    data.ctrl[4:] = 0.0
    b2 = ix.ball_qpos[1]
    data.qpos[b2:b2 + 3] = (-1.5, 1.5, model.geom_size[model.geom("ball2").id][0])
    data.qpos[b2 + 3:b2 + 7] = (1, 0, 0, 0)


def rebound_test(model_cfg: ModelConfig | None = None, onto: str = "floor", height: float = 1.0,
                 seconds: float = 1.5) -> dict:
    """[thesis] 5.2: the sand-filled balls do not bounce. Ball 1 dropped from rest, its lowest
    point `height` above the floor (onto="floor") or its centre `height` above the resting spot
    of the still, upright funnel (onto="funnel"); the rebound is the highest the centre rises
    after the first impact above where it ends (m)."""
    if onto not in ("floor", "funnel"):
        raise ValueError(f"onto must be 'floor' or 'funnel', got {onto!r}")
    cfg = model_cfg or ModelConfig()
    model = build_model(cfg)
    ix = Indices(model)
    data = mujoco.MjData(model)
    q = upright_pose(model)
    _place_idle(model, data, ix, q)
    b1 = ix.ball_qpos[0]
    r = cfg.ball.radius
    if onto == "floor":
        start = np.array([0.0, -1.5, height + r])
    else:
        mujoco.mj_forward(model, data)
        start = data.site_xpos[ix.funnel_site] + np.array([0.0, 0.0, height])
    data.qpos[b1:b1 + 3] = start
    data.qpos[b1 + 3:b1 + 7] = (1, 0, 0, 0)
    geom = model.geom("ball1").id
    z, touched = [], -1
    for k in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, data)
        z.append(float(data.qpos[b1 + 2]))
        if touched < 0 and _ball_contacts(model, data, geom):
            touched = k
    z = np.asarray(z)
    if touched < 0:
        raise RuntimeError(f"the ball dropped onto the {onto} never touched it within {seconds} s")
    rest = float(z[-1])
    # after the impact: the lowest point of the first compression, then the highest rise
    low = touched + int(np.argmin(z[touched:touched + int(0.2 / model.opt.timestep)]))
    return {"onto": onto, "height_m": height, "rebound_m": float(max(z[low:].max() - rest, 0.0)),
            "rest_z_m": rest, "impact_s": (touched + 1) * float(model.opt.timestep)}


def settle_test(model_cfg: ModelConfig | None = None, offset: float = 0.03, drop: float = 0.05,
                tolerance: float = 0.005, seconds: float = 2.0, directions: int = 4) -> dict:
    """A ball landing `offset` m off the axis of the still, upright funnel (dropped from rest
    `drop` m above the resting spot): the time from its first contact until its centre stays
    within `tolerance` of the resting spot on the axis (the worst of `directions` directions)."""
    cfg = model_cfg or ModelConfig()
    model = build_model(cfg)
    ix = Indices(model)
    data = mujoco.MjData(model)
    q = upright_pose(model)
    geom = model.geom("ball1").id
    b1 = ix.ball_qpos[0]
    dt = float(model.opt.timestep)
    times, finals = [], []
    for k in range(directions):
        a = 2 * np.pi * k / directions
        _place_idle(model, data, ix, q)
        mujoco.mj_forward(model, data)
        site = data.site_xpos[ix.funnel_site].copy()
        mat = data.site_xmat[ix.funnel_site].reshape(3, 3).copy()
        data.qpos[b1:b1 + 3] = site + mat @ np.array([offset * np.cos(a), offset * np.sin(a), drop])
        data.qpos[b1 + 3:b1 + 7] = (1, 0, 0, 0)
        touched, dist = -1, []
        for step in range(int(round(seconds / dt))):
            mujoco.mj_step(model, data)
            if touched < 0 and _ball_contacts(model, data, geom):
                touched = step
            rel = data.site_xmat[ix.funnel_site].reshape(3, 3).T @ (data.qpos[b1:b1 + 3] - data.site_xpos[ix.funnel_site])
            dist.append(float(np.hypot(rel[0], rel[1])))  # off the axis
        dist = np.asarray(dist)
        outside = np.flatnonzero(dist > tolerance)
        settled = (outside[-1] + 1) if outside.size else 0
        times.append(np.inf if settled >= len(dist) else max(settled - max(touched, 0), 0) * dt)
        finals.append(float(dist[-1]))
    return {"offset_m": offset, "drop_m": drop, "tolerance_m": tolerance, "settle_s": times,
            "worst_settle_s": float(max(times)), "final_off_axis_m": finals}


if __name__ == "__main__":
    import sys

    result = drop_test()
    result["command"] = "python -m envs.centring " + " ".join(sys.argv[1:])
    text = json.dumps(result, indent=1)
    print(text)
    if len(sys.argv) > 1:  # python -m envs.centring results/centring.json
        with open(sys.argv[1], "w") as f:
            f.write(text)
