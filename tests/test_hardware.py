"""The WAM adapter against the sim twin over loopback: twin equality, the runner, safety, operator,
tracking and the WAM seam. Faults, security and fuzzing: tests/test_hardware_faults.py."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
import crash
from test_hardware_common import (DATA, PY, ROOT, address, env_kwargs, expert, free_port, make_server, python_env,
                                  raw_call, start_server_process, thetas, twin_state)

from envs.config import task_config
from envs.episodic import JugglingEpisodicEnv
from envs.hardware import protocol as P
from envs.hardware.backends.base import NotConfigured
from envs.hardware.backends.controller import WamController
from envs.hardware.backends.sim import SimBackend
from envs.hardware.backends.wam import WamBackend
from envs.hardware.client.env import CorruptedTooOften, SafetyRejected, WamEpisodicEnv
from envs.hardware.client.operator import OperatorAbort
from envs.hardware.safety import CHECKS, Rejection, SafetyChecker
from envs.hardware.server.server import WamServer, build_server
from envs.hardware.tracking import ReplaySource, Track, corruption_reasons, frame_from_natnet, juggling_duration
from envs.policy import LOWER, UPPER


@pytest.fixture
def server(tmp_path):
    s = make_server(tmp_path)
    yield s
    s.stop()


# ----------------------------------------------------------------------------- the twin
def test_twin_step_and_evaluate_equal_the_simulation_env(server, tmp_path):
    """Same theta and seeds: every key of env=wam (sim backend) equals env=sim, bit for bit, under
    the default physics (v3: the WAM's held 500 Hz torque, RK4 at the tick) through the server and its client."""
    from envs.config import physics_configs

    assert server.backend.model_cfg == physics_configs("v3")[0]
    th = torch.as_tensor(thetas(5, std=0.004, seed=1))
    wam = WamEpisodicEnv(5, seed=40, **env_kwargs(server, tmp_path, heartbeat_address=f"tcp://127.0.0.1:{server.pub_port}"))
    sim = JugglingEpisodicEnv(5, noise="default", seed=40, time_limit=1.5)
    try:
        a = wam.step(TensorDict({"action": th}, [5]))["next"]
        b = sim.step(TensorDict({"action": th}, [5]))["next"]
        for k in ("reward", "duration", "catches", "peak_acc_g", "torque_limit_fraction", "clips", "seed", "done"):
            assert torch.equal(a[k], b[k]), k
        assert len(set(a["duration"].flatten().tolist())) > 1  # the batch is not trivially equal
        assert wam.observation_spec == sim.observation_spec and wam.reward_spec == sim.reward_spec
        assert wam.action_spec == sim.action_spec
        ea, eb = wam.evaluate(th[0], 3, seed=9), sim.evaluate(th[0], 3, seed=9)
        for k in ("duration", "catches", "seeds"):
            np.testing.assert_array_equal(ea[k], eb[k])
        assert server.backend.executions == 8
    finally:
        wam.close()
        sim.close()


def test_benchmark_train_env_wam_equals_env_sim_and_resumes_without_reexecuting(tmp_path):
    """Two updates of CMA-ES through benchmark.train: env=wam (server backend=sim, scripted operator)
    gives the durations of env=sim. The wam run is killed inside update 2 (after its rollouts, before
    its checkpoint) and resumed: no completed rollout is executed twice."""
    port, pub = free_port(), free_port()
    proc = start_server_process(tmp_path, port, pub, "backend.time_limit=1.5")
    n, updates, evals = 4, 2, 2
    common = ["algo=cmaes", "noise=default", "seed=3", f"rollouts_per_update={n}", f"updates={updates}",
              f"eval_rollouts={evals}", "env.time_limit=1.5", "progress=false"]
    # one answer per executed rollout: n per update, evals after update 0, 1 and 2
    answers = n * updates + evals * (updates + 1)
    wam = common + ["env=wam", f"env.address=tcp://127.0.0.1:{port}", f"env.heartbeat_address=tcp://127.0.0.1:{pub}",
                    "env.operator=scripted", "env.request_timeout=20", f"hydra.run.dir={tmp_path / 'wam'}",
                    "env.operator_script=[" + ",".join(["y"] * answers) + "]"]  # resume needs the same config
    try:
        crashed = subprocess.run([PY, "-m", "benchmark.train", *wam],
                                 cwd=ROOT, env=crash.killed(crash.IN_UPDATE, 2, python_env()), capture_output=True, text=True,
                                 timeout=300)
        assert crashed.returncode == 75, crashed.stderr[-3000:]
        done_before = raw_call(f"tcp://127.0.0.1:{port}", "status")["result"]["executions"]
        assert done_before == answers - evals  # everything but the evaluation after update 2
        resumed = subprocess.run([PY, "-m", "benchmark.train", *wam, "resume=true"],
                                 cwd=ROOT, env=python_env(), capture_output=True, text=True, timeout=300)
        assert resumed.returncode == 0, resumed.stderr[-3000:]
        sim = subprocess.run([PY, "-m", "benchmark.train", *common, "env=sim", f"hydra.run.dir={tmp_path / 'sim'}"],
                             cwd=ROOT, env=python_env(), capture_output=True, text=True, timeout=300)
        assert sim.returncode == 0, sim.stderr[-3000:]
        status = raw_call(f"tcp://127.0.0.1:{port}", "status")["result"]
    finally:
        proc.terminate()
        proc.wait(timeout=30)

    def rows(d):
        out = {}
        for line in (tmp_path / d / "rollouts.jsonl").read_text().splitlines():
            r = json.loads(line)
            out[(r["update"], r["index"])] = r
        return out

    rw, rs = rows("wam"), rows("sim")
    assert sorted(rw) == sorted(rs) and len(rs) == n * updates
    for key in rs:
        assert rw[key]["duration"] == rs[key]["duration"] and rw[key]["seed"] == rs[key]["seed"]
        assert rw[key]["theta"] == rs[key]["theta"]
    sw = json.loads((tmp_path / "wam" / "summary.json").read_text())
    ss = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert sw["mean_policy_duration_per_update"] == ss["mean_policy_duration_per_update"]
    assert sw["final_mean"] == ss["final_mean"]
    # no rollout executed twice: every completed id once, and the twin ran exactly that many
    events = [json.loads(x) for x in (tmp_path / "store" / "events.jsonl").read_text().splitlines()]
    completed = [e["rollout_id"] for e in events if e["event"] == "completed"]
    assert len(completed) == len(set(completed)) == answers
    assert status["executions"] == answers
    # the operator was asked once per executed rollout: the resumed run found the others in its journal
    notes = [json.loads(x) for x in (tmp_path / "wam" / "wam_journal" / "events.jsonl").read_text().splitlines()]
    assert sum(e["event"] == "operator_confirmed" for e in notes) == answers


# ----------------------------------------------------------------------------- safety
def _with(theta, **changes):
    th = theta.copy()
    for i, v in changes.items():
        th[int(i[1:])] = v
    return th


def _velocity_theta():
    # joint 0 swings 2.4 rad in 0.3 s: 12 rad/s > 10, at 160 rad/s^2 (within the acceleration limit)
    return _with(expert(), p3=2.3, p9=0.095, p10=0.395)


def _acceleration_theta():
    # joint 1 moves 0.15 rad in 30 ms: 7.5 rad/s (within the limit) but 1000 rad/s^2 > 600
    return _with(expert(), p0=-0.1, p1=1.05, p2=1.2, p9=0.03)


def _workspace_theta():
    # slow yaw of the whole movement to joint 0 = 1.2 rad: the funnel leaves the workspace box in y
    return _with(expert(), p0=1.2, p3=1.2, p6=1.2, p12=1.2, p15=1.2, p18=1.2, p19=1.2, p9=0.28)


UNSAFE = [
    # (check, params, server safety overrides, joint)
    ("shape", lambda: expert()[:20].tolist(), {}, None),
    ("finite", lambda: _with(expert(), p4=float("nan")).tolist(), {}, None),
    ("bounds", lambda: _with(expert(), p1=UPPER[1] + 0.01).tolist(), {}, 1),
    ("bounds", lambda: _with(expert(), p9=0.5, p10=0.45).tolist(), {}, None),  # stroke times out of order
    ("joint_position", lambda: _with(expert(), p4=1.96).tolist(), {}, 1),  # within the 0.05 rad margin
    ("joint_velocity", lambda: _velocity_theta().tolist(), {}, 0),
    ("joint_acceleration", lambda: _acceleration_theta().tolist(), {}, 1),
    # the expert's reference needs 1.4x J1's clip limit by inverse dynamics: a strict lab setting rejects it
    ("torque", lambda: expert().tolist(), {"torque_fraction": 1.0}, 1),
    ("workspace", lambda: _workspace_theta().tolist(), {}, None),
]


@pytest.mark.parametrize("check,params,safety,joint", UNSAFE, ids=[f"{u[0]}-{i}" for i, u in enumerate(UNSAFE)])
def test_each_safety_check_rejects_and_the_twin_does_not_move(tmp_path, check, params, safety, joint):
    srv = make_server(tmp_path, safety=safety)
    try:
        before = twin_state(srv)
        p = params()
        for call in ("validate", "execute"):
            args = {"params": p, "time_limit": 1.5}
            if call == "execute":
                args.update(rollout_id=f"t:{check}:0", seed=1)
            rep = raw_call(address(srv), call, **args)
            assert rep["status"] == "rejected", rep
            assert rep["error"]["check"] == check, rep["error"]
            if joint is not None:
                assert rep["error"]["joint"] == joint
            assert twin_state(srv) == before  # not one step of the arm
        # the client refuses it too, before sending anything
        if check not in ("shape",):
            env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, safety=safety))
            try:
                with pytest.raises(SafetyRejected, match=check):
                    env.evaluate(np.asarray(p), 1, seed=1)
            finally:
                env.close()
        assert twin_state(srv) == before
    finally:
        srv.stop()


def test_schema_check_names_the_field(server):
    before = twin_state(server)
    bad = [dict(rollout_id="x:0", params="not a list", seed=1),
           dict(rollout_id="x:0", params=expert().tolist()),  # no seed
           dict(rollout_id="bad id with spaces", params=expert().tolist(), seed=1),
           dict(rollout_id="x:0", params=expert().tolist(), seed=-3),
           dict(rollout_id="x:0", params=expert().tolist(), seed=1, speed=2.0)]
    fields = ["args.params", "args.seed", "args.rollout_id", "args.seed", "args.speed"]
    for args, field in zip(bad, fields):
        rep = raw_call(address(server), "execute", **args)
        assert rep["status"] == "error" and rep["error"]["code"] == "schema" and rep["error"]["field"] == field, rep
    rep = raw_call(address(server), "execute", rollout_id="x:0", params=["a"] * 21, seed=1)
    assert rep["status"] == "rejected" and rep["error"]["check"] == "schema"
    rep = raw_call(address(server), "execute", rollout_id="x:0", params=expert().tolist(), seed=1, time_limit=99.0)
    assert rep["status"] == "rejected" and rep["error"]["check"] == "schema" and "time_limit" in rep["error"]["message"]
    assert twin_state(server) == before
    assert set(c for c, *_ in UNSAFE) | {"schema", "start_state"} == set(CHECKS)


def test_start_state_mismatch_is_rejected_or_moved_slowly_and_checked(tmp_path):
    start = np.array([-0.10, 1.20, 0.0, 1.25])
    # auto move off: a start mismatch is rejected, nothing moves
    srv = make_server(tmp_path / "a", initial_q=start + [0.0, 0.1, 0.0, 0.0], safety={"auto_move_to_start": False})
    try:
        before = twin_state(srv)
        rep = raw_call(address(srv), "execute", rollout_id="s:0", params=expert().tolist(), seed=1)
        assert rep["status"] == "rejected" and rep["error"]["check"] == "start_state" and rep["error"]["joint"] == 1
        assert twin_state(srv) == before
    finally:
        srv.stop()
    # measured joints outside the joint range (unknown state): the move to the start is itself rejected
    srv = make_server(tmp_path / "b", initial_q=[0.0, 2.2, 0.0, 1.2])
    try:
        before = twin_state(srv)
        rep = raw_call(address(srv), "execute", rollout_id="s:0", params=expert().tolist(), seed=1)
        assert rep["status"] == "rejected" and rep["error"]["check"] == "start_state", rep
        assert twin_state(srv) == before
    finally:
        srv.stop()
    # auto move on: a slow checked move first, then the rollout
    srv = make_server(tmp_path / "c", initial_q=start + [0.3, -0.2, 0.0, 0.1])
    try:
        rep = raw_call(address(srv), "execute", rollout_id="s:0", params=expert().tolist(), seed=1)
        assert rep["status"] == "ok" and rep["result"]["moved_to_start"] is True
        assert srv.backend.moves == 1 and srv.backend.executions == 1
    finally:
        srv.stop()
    # the move is slow: its peak speed is the configured move_velocity
    ch = SafetyChecker()
    move = ch.check_move(start + [0.3, -0.2, 0.0, 0.1], start)
    assert np.abs(move.qd).max() <= ch.cfg.move_velocity + 1e-9 and move.kind == "move"
    np.testing.assert_allclose(move.q[-1], start)


def test_the_executed_array_is_the_checked_one():
    ch = SafetyChecker()
    traj = ch.check_rollout(expert(), 1.0)
    with pytest.raises(ValueError):
        traj.ctrl[10, 0] = 3.0  # read-only
    # the policy's own control sequence, unchanged
    from envs.policy import control_sequence
    ctrl, _ = control_sequence(expert(), traj.n_steps, ch.dt, warn=False)
    np.testing.assert_array_equal(traj.ctrl, ctrl)
    forged = np.array(traj.ctrl)
    forged[100, 1] += 0.5
    traj.ctrl = forged
    be = SimBackend(task_cfg=task_config(noise="none", time_limit=1.0))
    with pytest.raises(RuntimeError, match="changed after its safety check"):
        be.execute(traj, None, 1.0)
    assert be.executions == 0


def test_whole_parameter_box_is_checked_without_crashing():
    """Random vectors inside the box are either accepted or rejected with a named check."""
    ch = SafetyChecker()
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(30):
        th = LOWER + (UPPER - LOWER) * rng.random(21)
        try:
            ch.check_rollout(th, 0.5)
            seen.add("ok")
        except Rejection as r:
            assert r.check in CHECKS
            seen.add(r.check)
    assert seen - {"ok"}


# ----------------------------------------------------------------------------- operator and corrupted rollouts
def test_corrupted_rollouts_are_repeated_with_the_same_params_and_every_reason_logged(tmp_path):
    srv = make_server(tmp_path, inject=[{"seed": 5, "reason": "mocap_lost", "times": 1},
                                        {"seed": 6, "reason": "release_not_detected", "times": 1},
                                        {"seed": 7, "reason": "ball_count", "times": 1}])
    try:
        # a rollout the server found corrupted is not reviewed by the operator
        answers = ["y",  # seed 5 attempt 0: corrupted by the server's mocap check
                   "y", "ok",  # seed 5 attempt 1
                   "y", "y", "ok",  # seed 6: release_not_detected, then fine
                   "y", "y", "ok",  # seed 7: ball_count, then fine
                   "y", "c launcher fired twice", "y", "ok"]  # seed 8: the operator marks it
        env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, operator="scripted", operator_script=answers,
                                             operator_review=True))
        th = expert()
        out = env.evaluate(th, 4, seed=5)
        assert srv.backend.executions == 8
        assert not env.operator.answers  # every scripted answer was asked for
        sim = JugglingEpisodicEnv(1, noise="default", time_limit=1.5).evaluate(th, 4, seed=5)
        np.testing.assert_array_equal(out["duration"], sim["duration"])  # the repeat has the same params and seed
        recs = [json.loads(x) for x in (tmp_path / "journal" / "rollouts.jsonl").read_text().splitlines()]
        corrupted = [r for r in recs if r["status"] == "corrupted"]
        assert [r["seed"] for r in corrupted] == [5, 6, 7, 8]
        assert corrupted[0]["reasons"][0].startswith("mocap_lost")
        assert corrupted[1]["reasons"][0].startswith("release_not_detected")
        assert corrupted[2]["reasons"][0].startswith("ball_count")
        assert corrupted[3]["reasons"] == ["operator: launcher fired twice"]
        assert all(r["attempt"] == 1 for r in recs if r["status"] == "ok")
        events = (tmp_path / "store" / "events.jsonl").read_text()
        assert "mocap_lost" in events and "ball_count" in events
        # the operator's mark is in the server's store too: a replay of that id says corrupted
        marked = corrupted[3]["rollout_id"]
        ev = [json.loads(x) for x in events.splitlines()]
        assert [e["reason"] for e in ev if e["event"] == "corrupted" and e.get("by") == "operator"] == \
            ["launcher fired twice"]
        rep = raw_call(address(srv), "execute", rollout_id=marked, params=th.tolist(), seed=8, time_limit=1.5)
        assert rep["status"] == "corrupted" and rep["result"]["replayed"]
        assert rep["result"]["reasons"] == ["operator: launcher fired twice"]
        assert srv.backend.executions == 8
        env.close()
    finally:
        srv.stop()


def test_mark_corrupted_needs_a_stored_rollout_and_a_reason(tmp_path):
    srv = make_server(tmp_path)
    try:
        addr = address(srv)
        rep = raw_call(addr, "mark_corrupted", rollout_id="x:train:1:abc:0", reason="ball hit the ceiling")
        assert rep["status"] == "error" and rep["error"]["code"] == "unknown_rollout"
        assert rep["error"]["field"] == "args.rollout_id"
        for bad, field in (({"rollout_id": "x:1", "reason": ""}, "args.reason"),
                           ({"rollout_id": "x:1", "reason": 3}, "args.reason"),
                           ({"rollout_id": "bad id!", "reason": "r"}, "args.rollout_id"),
                           ({"rollout_id": "x:1"}, "args.reason")):
            rep = raw_call(addr, "mark_corrupted", **bad)
            assert rep["status"] == "error" and rep["error"]["field"] == field, (bad, rep)
        ok = raw_call(addr, "execute", rollout_id="r:1", params=expert().tolist(), seed=1, time_limit=1.0)
        assert ok["status"] == "ok"
        for _ in range(2):  # marking twice changes nothing more
            rep = raw_call(addr, "mark_corrupted", rollout_id="r:1", reason="two balls launched")
            assert rep["status"] == "ok" and rep["result"]["reasons"] == ["operator: two balls launched"]
        again = raw_call(addr, "execute", rollout_id="r:1", params=expert().tolist(), seed=1, time_limit=1.0)
        assert again["status"] == "corrupted" and again["result"]["duration"] == ok["result"]["duration"]
        assert srv.backend.executions == 1
    finally:
        srv.stop()


def test_corrupted_too_often_and_operator_abort_fail_closed(tmp_path):
    srv = make_server(tmp_path, inject=[{"seed": 2, "reason": "mocap_lost", "times": 10}])
    try:
        env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, max_corrupted_repeats=2))
        with pytest.raises(CorruptedTooOften, match="mocap_lost"):
            env.evaluate(expert(), 1, seed=2)
        assert srv.backend.executions == 3  # the first try and two repeats
        env.close()
        env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path / "b", operator="scripted", operator_script=["a"]))
        with pytest.raises(OperatorAbort):
            env.evaluate(expert(), 1, seed=3)
        env.close()
        env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path / "c", operator="scripted", operator_script=["y"]))
        env.evaluate(expert(), 1, seed=3)
        with pytest.raises(OperatorAbort, match="ran out"):  # never a guessed confirmation
            env.evaluate(expert(), 1, seed=4)
        env.close()
        assert srv.backend.executions == 4
    finally:
        srv.stop()


# ----------------------------------------------------------------------------- tracking
def test_mocap_reward_over_timestamps_and_automatic_checks():
    ok = ReplaySource(DATA / "ok.jsonl").stop().shifted(12.5)
    d = juggling_duration(ok, 0.6, 2.0)
    assert abs(d - 2.0) < 1 / 120 + 1e-9 and corruption_reasons(ok, d, 2.0) == []
    # the reward uses the mocap timestamps, not frame order or arrival: shuffled arrival, same reward
    late = Track(ok.t + 0.0, ok.pos.copy(), ok.valid.copy(), ok.frame)
    late.pos[60:, 0, 2] = 0.1  # ball 1 on the floor from frame 60 on
    assert juggling_duration(late, 0.6, 2.0) == pytest.approx(ok.t[59])
    occl = ReplaySource(DATA / "occluded.jsonl").stop().shifted(12.5)
    assert any(r.startswith("mocap_lost") for r in corruption_reasons(occl, juggling_duration(occl, 0.6, 2.0), 2.0))
    one = ReplaySource(DATA / "one_ball.jsonl").stop().shifted(12.5)
    assert any(r.startswith("ball_count") for r in corruption_reasons(one, juggling_duration(one, 0.6, 2.0), 2.0))


def test_natnet_frames_use_motive_timestamps():
    natnet = pytest.importorskip("natnet")
    from natnet.data_frame import DataFrame, FramePrefix, FrameSuffix, RigidBody

    def frame(n, ts, bodies):
        return DataFrame(FramePrefix(n), (), (), tuple(bodies), (), (), (), (), (),
                         FrameSuffix(0, 0, ts, None, None, None, 0, False, False))

    f = frame(7, 123.456, [RigidBody(2, (0.9, 0.1, 2.5), (0, 0, 0, 1), None, True, 0.0),
                           RigidBody(1, (0.8, 0.0, 1.1), (0, 0, 0, 1), None, False, 0.0),
                           RigidBody(9, (5, 5, 5), (0, 0, 0, 1), None, True, 0.0)])
    t, num, pos, valid = frame_from_natnet(f, (1, 2))
    assert (t, num) == (123.456, 7)
    np.testing.assert_allclose(pos, [[0.8, 0.0, 1.1], [0.9, 0.1, 2.5]])
    assert valid.tolist() == [False, True]
    assert natnet.NatNetClient  # the source wraps this client


# ----------------------------------------------------------------------------- the WAM seam
class PerfectTracker(WamController):
    """A stand-in for a lab's controller: follows the reference exactly."""

    def __init__(self):
        self.q = np.array([-0.10, 1.20, 0.0, 1.25])
        self.runs = 0

    def joint_positions(self):
        return self.q.copy()

    def run(self, ctrl, dt, abort, on_start):
        on_start()
        self.runs += 1
        self.q = ctrl[-1, :4].copy()
        return {"t": np.arange(len(ctrl)) * dt, "q": ctrl[:, :4], "qd": ctrl[:, 4:], "tau": np.zeros((len(ctrl), 4))}

    def stop(self):
        self.stops = getattr(self, "stops", 0) + 1

    def watchdog_arm(self, timeout):
        self.armed = timeout

    def watchdog_kick(self):
        self.kicks = getattr(self, "kicks", 0) + 1

    def watchdog_disarm(self):
        self.armed = None

    def watchdog_tripped(self):
        return None


class NoWatchdog(WamController):
    def joint_positions(self):
        return np.zeros(4)

    def run(self, ctrl, dt, abort, on_start):
        raise AssertionError("never called")

    def stop(self):
        pass


def test_wam_backend_fails_closed_until_configured_and_runs_a_lab_controller(tmp_path):
    cfg = {"backend": {"name": "wam", "controller": None, "time_limit": 2.0,
                       "tracking": {"source": "replay", "replay_file": str(DATA / "ok.jsonl")}},
           "store_dir": str(tmp_path / "s"), "bind": "tcp://127.0.0.1:*", "pub_bind": None}
    with pytest.raises(NotConfigured, match="Refusing to run"):
        build_server(cfg)
    with pytest.raises(NotConfigured, match="tracking"):
        WamBackend(PerfectTracker(), None)
    # a controller without the watchdog hooks may not drive the arm
    with pytest.raises(NotConfigured, match="watchdog_arm"):
        WamBackend(NoWatchdog(), ReplaySource(DATA / "ok.jsonl"))
    replay = ReplaySource(DATA / "ok.jsonl")
    replay._clock = 12.5  # the mocap clock reads 12.5 s when the trajectory starts
    ctrl = PerfectTracker()
    srv = WamServer(WamBackend(ctrl, replay, task_cfg=task_config(time_limit=2.0), release_timeout=None),
                    SafetyChecker(), tmp_path / "store", bind="tcp://127.0.0.1:*", pub_bind=None,
                    max_time_limit=2.0).start()
    try:
        rep = raw_call(address(srv), "execute", rollout_id="w:0", params=expert().tolist(), seed=1, time_limit=2.0)
        assert rep["status"] == "ok", rep
        res = rep["result"]
        assert res["backend"] == "wam" and ctrl.runs == 1
        assert ctrl.armed is None  # armed for the motion, disarmed after it
        assert abs(res["duration"] - 2.0) < 1 / 120 + 1e-9  # from the replayed frames
        assert res["metrics"]["catches"] >= 1 and res["metrics"]["peak_acc_g"] > 1.0
        np.testing.assert_array_equal(res["logs"]["q"], SafetyChecker().check_rollout(expert(), 2.0).q)
        rep = raw_call(address(srv), "execute", rollout_id="w:1", params=_velocity_theta().tolist(), seed=1)
        assert rep["status"] == "rejected" and ctrl.runs == 1
    finally:
        srv.stop()


def test_wam_backend_starts_at_the_detected_release_and_never_moves_without_one(tmp_path):
    ctrl = PerfectTracker()
    replay = ReplaySource(DATA / "ok.jsonl")
    replay._clock = 12.0  # streaming from before the recording's start
    be = WamBackend(ctrl, replay, task_cfg=task_config(time_limit=2.0), release_timeout=1.0)
    srv = WamServer(be, SafetyChecker(), tmp_path / "a", bind="tcp://127.0.0.1:*", pub_bind=None,
                    max_time_limit=2.0).start()
    try:
        res = raw_call(address(srv), "execute", rollout_id="r:0", params=expert().tolist(), seed=1)["result"]
        # the first frames already show the ball falling: the episode starts two frames in
        assert 2.0 - 3 / 120 < res["duration"] < 2.0 and ctrl.runs == 1
    finally:
        srv.stop()
    # a launcher that did not release: ball 2 hangs still, the arm never moves, the attempt is corrupted
    lines = [json.loads(x) for x in (DATA / "ok.jsonl").read_text().splitlines()]
    for r in lines:
        r["pos"][1] = lines[0]["pos"][1]
    stuck = tmp_path / "stuck.jsonl"
    stuck.write_text("".join(json.dumps(r) + "\n" for r in lines))
    replay = ReplaySource(stuck)
    replay._clock = 12.0
    ctrl = PerfectTracker()  # at the start pose: no move to the start needed
    srv = WamServer(WamBackend(ctrl, replay, task_cfg=task_config(time_limit=2.0), release_timeout=0.3),
                    SafetyChecker(), tmp_path / "b", bind="tcp://127.0.0.1:*", pub_bind=None,
                    max_time_limit=2.0).start()
    try:
        rep = raw_call(address(srv), "execute", rollout_id="r:1", params=expert().tolist(), seed=1)
        assert rep["status"] == "corrupted" and rep["result"]["reasons"][0].startswith("release_not_detected")
        assert rep["result"]["duration"] == 0.0 and ctrl.runs == 0
    finally:
        srv.stop()


def test_server_command_line_builds_from_hydra_config(tmp_path):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
        cfg = compose("server", overrides=["backend=sim", f"store_dir={tmp_path}", "bind=tcp://127.0.0.1:*",
                                           "pub_bind=null", "backend.time_limit=2.0", "safety.joint_margin=0.1"])
        srv = build_server(cfg)
        assert srv.backend.name == "sim" and srv.checker.cfg.joint_margin == 0.1 and srv.max_time_limit == 2.0
        from envs.hardware.safety import SafetyConfig, safety_config
        defaults = compose("server", overrides=[f"store_dir={tmp_path}"])
        assert safety_config(**OmegaConf.to_container(defaults.safety)) == SafetyConfig()  # the yaml lists the defaults
        # the physics version names the twin's and the checker's model; an unknown one is refused
        from envs.config import physics_configs
        assert srv.backend.model_cfg == srv.checker.model_cfg == physics_configs("v3")[0]
        v3 = build_server(compose("server", overrides=[f"store_dir={tmp_path}", "bind=tcp://127.0.0.1:*",
                                                       "pub_bind=null", "physics=v3", "+model.ball.mass=0.06"]))
        assert v3.backend.model_cfg == v3.checker.model_cfg == physics_configs("v3", model={"ball": {"mass": 0.06}})[0]
        with pytest.raises(ValueError, match=r"^physics must be one of \['v0', 'v1', 'v2', 'v3'\] \(got 'v9'\)"):
            build_server(compose("server", overrides=[f"store_dir={tmp_path}", "physics=v9"]))
        with pytest.raises(ValueError, match="requires CURVE"):
            build_server(compose("server", overrides=["bind=tcp://0.0.0.0:5999", f"store_dir={tmp_path}"]))
        with pytest.raises(ValueError, match="unknown safety field"):
            build_server(compose("server", overrides=[f"store_dir={tmp_path}", "+safety.speed=3"]))
    assert P.PROTOCOL_VERSION == 1 and threading.active_count() >= 1
    assert Path(DATA / "README.md").exists()


def test_go_home_is_a_checked_slow_move_and_validate_reports_the_move(tmp_path):
    srv = make_server(tmp_path, initial_q=[0.2, 1.0, 0.0, 1.1])
    try:
        rep = raw_call(address(srv), "validate", params=expert().tolist(), time_limit=1.0)
        assert rep["status"] == "ok" and rep["result"]["move_to_start"] is True and rep["result"]["n_steps"] == 500
        assert srv.backend.moves == 0  # validate never moves
        rep = raw_call(address(srv), "go_home")
        assert rep["status"] == "ok" and srv.backend.moves == 1 and srv.backend.executions == 0
        np.testing.assert_allclose(rep["result"]["q"], [-0.10, 1.20, 0.0, 1.25])
    finally:
        srv.stop()


def test_twin_reports_a_120hz_mocap_duration_beside_the_500hz_one(tmp_path):
    backend = SimBackend(task_cfg=task_config(noise="default", time_limit=1.5), mocap_rate=120.0)
    srv = WamServer(backend, SafetyChecker(), tmp_path / "store", bind="tcp://127.0.0.1:*", pub_bind=None,
                    max_time_limit=1.5).start()
    try:
        for seed in (1, 2):
            res = raw_call(address(srv), "execute", rollout_id=f"m:{seed}", params=expert().tolist(), seed=seed)["result"]
            m = res["metrics"]
            assert m["duration"] == m["sim_duration"]  # the reward: 500 Hz frames, exactly the simulator's
            assert abs(m["duration_mocap"] - m["duration"]) <= 1 / 120 + 1e-9
    finally:
        srv.stop()


def test_twin_study_command_reports_equality():
    from envs.hardware.tools.twin import measure

    res = measure(3, 0.6, "default", seed=1)
    assert res["all_equal"] and res["max_abs_duration_difference"] == 0.0
    assert res["wall_seconds_per_rollout_wam"] > 0 and res["stored_reply_bytes_per_rollout"] > 1000


def test_sim_backend_carries_the_warm_start_across_chunks_like_the_simulator():
    from envs.config import ModelConfig, PhysicsConfig
    from envs.simulate import Simulator

    warm = ModelConfig(physics=PhysicsConfig(warmstart=True))
    task = task_config(noise="default", time_limit=1.5)
    traj = SafetyChecker().check_rollout(expert(), 1.5)
    out = SimBackend(warm, task, chunk_seconds=0.1).execute(traj, 3, 1.5, early_stop=False)
    sim = Simulator(warm, task, num_threads=1)
    ref = sim.rollout(expert()[None], seeds=[3], record=True, early_stop=False)
    np.testing.assert_array_equal(np.asarray(out["logs"]["q"]), ref.state[0][:, 1 + sim.ix.arm_qpos])
    assert out["metrics"]["sim_duration"] == ref.duration[0]


def test_the_twin_holds_each_2ms_tick_over_the_substeps_like_the_simulator():
    """physics v1 (1 ms steps, 2 per control tick): the checked trajectory is sampled at the
    WAM's 2 ms tick, the twin holds each tick over two physics steps, and its rollout is the
    simulator's, state for state."""
    from envs.config import physics_configs
    from envs.simulate import Simulator

    model, task = physics_configs("v1")
    task = dataclasses.replace(task, noise=task_config(noise="default").noise, time_limit=1.2)
    traj = SafetyChecker(model_cfg=model).check_rollout(expert(), 1.2)
    assert traj.dt == 0.002 and traj.n_steps == 600
    out = SimBackend(model, task, chunk_seconds=0.05).execute(traj, 5, 1.2, early_stop=False)
    sim = Simulator(model, task, num_threads=1)
    ref = sim.rollout(expert()[None], seeds=[5], record=True, early_stop=False)
    np.testing.assert_array_equal(np.asarray(out["logs"]["q"]), sim.ix.state.arm_positions(ref.state[0]))
    assert out["metrics"]["sim_duration"] == ref.duration[0]
    assert out["metrics"]["catches"] == ref.catches[0]
