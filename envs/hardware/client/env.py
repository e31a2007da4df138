"""`WamEpisodicEnv`: the episodic TorchRL env of envs.episodic, on the robot through the protocol.

The same specs and keys as `JugglingEpisodicEnv` (action theta [N, 21] float64; reward and
duration, catches, peak_acc_g, torque_limit_fraction, clips [N, 1] float64; seed [N, 1] int64;
done/terminated), so `python -m benchmark.train env=wam ...` runs any learner unchanged. A batch
is executed as rollouts one after another, each one request to the server.

Fails closed on any doubt: no server, another protocol version, a twin with other noise or
limits than asked for, a safety rejection (checked here before sending, and on the server),
an operator abort, a rollout corrupted more often than `max_corrupted_repeats`: it raises,
it never returns a made-up duration.

Per rollout attempt: the operator confirms the reset; execute(rollout_id, params, seed) is sent
(the id is deterministic: run id, kind, seed, parameter digest, attempt); the reply's mocap
frames give the reward here (`tracking.juggling_duration`, which must equal the server's); a
corrupted rollout (server checks or the operator's review) is repeated with the same params;
every result and reason goes to the journal first, and a rollout found there is not sent again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from envs.config import TaskConfig, task_config
from envs.hardware import protocol as P
from envs.hardware.client.client import ProtocolMismatch, ServerError, WamClient
from envs.hardware.client.journal import ClientJournal
from envs.hardware.client.operator import OperatorAbort, make_operator
from envs.hardware.safety import Rejection, SafetyChecker, safety_config
from envs.hardware.tracking import Track, juggling_duration
from envs.policy import LOWER, N_PARAMS, UPPER, PolicyConfig

from envs.episodic import (  # noqa: E402  (the same keys and specs)
    OBS_KEYS, episodic_reset_output, episodic_step_output, set_episodic_specs)


class SafetyRejected(RuntimeError):
    """A parameter vector failed a safety check (client or server): nothing moved."""

    def __init__(self, where: str, rejection: dict):
        super().__init__(f"{where}: rejected by the '{rejection.get('check')}' check "
                         f"(joint {rejection.get('joint')}, t = {rejection.get('time')} s): {rejection.get('message')}")
        self.rejection = rejection


class RolloutAborted(RuntimeError):
    """The rollout was aborted (abort call, the robot's stop, or the operator)."""


class CorruptedTooOften(RuntimeError):
    """A rollout stayed corrupted after max_corrupted_repeats repeats."""


class WamEpisodicEnv(EnvBase):
    """TorchRL env over the WAM protocol. Args (configs/env/wam.yaml):

        population, noise, seed: as JugglingEpisodicEnv (the runner passes them). For the sim
            twin the server's noise must equal `noise` (checked); on the robot it is reality.
        address: the server's request socket; heartbeat_address: its PUB socket (or null).
        time_limit, reward_threshold: as JugglingEpisodicEnv; the server must allow them.
        request_timeout (s per try), retries: a try without a reply closes and remakes the socket.
        server_public_key, client_secret_key: CURVE key files (needed off loopback).
        operator: terminal | scripted | auto; operator_script (list), operator_script_file;
            operator_review: ask after each rollout whether to mark it corrupted.
        journal_dir: where results are journaled (default ./wam_journal); run_id: the prefix of
            rollout ids (default: derived from the journal's path when it is made, then kept in
            the journal, so a resumed run gets the same ids).
        max_corrupted_repeats: repeats of a corrupted rollout with the same params.
        safety: SafetyConfig overrides for the client-side checks (the server has its own).
    """

    def __init__(self, population: int = 25, *, noise: str | dict | None = "default", seed: int = 0,
                 address: str = "tcp://127.0.0.1:5555", heartbeat_address: str | None = None,
                 time_limit: float = 10.0, reward_threshold: float = 0.6, request_timeout: float = 30.0,
                 retries: int = 5, server_public_key: str | None = None, client_secret_key: str | None = None,
                 operator: str = "terminal", operator_script=None, operator_script_file: str | None = None,
                 operator_review: bool = False, journal_dir: str | None = None, run_id: str | None = None,
                 max_corrupted_repeats: int = 3, safety: dict | None = None, check_noise: bool = True,
                 device: str = "cpu"):
        if not isinstance(population, int) or population < 1:
            raise ValueError(f"population must be an integer >= 1, got {population!r}")
        if not (isinstance(time_limit, (int, float)) and math.isfinite(time_limit) and time_limit > 0):
            raise ValueError(f"time_limit must be > 0 s, got {time_limit!r}")
        if not isinstance(max_corrupted_repeats, int) or max_corrupted_repeats < 0:
            raise ValueError(f"max_corrupted_repeats must be an integer >= 0, got {max_corrupted_repeats!r}")
        super().__init__(device=device, batch_size=torch.Size([population]))
        self.population = population
        self._next_seed = int(seed)
        self._task_cfg = dataclasses.replace(task_config(noise=noise) if noise is not None else TaskConfig(),
                                             time_limit=float(time_limit), reward_threshold=float(reward_threshold))
        self.policy_cfg = PolicyConfig()
        self.checker = SafetyChecker(safety_config(**(safety or {})), policy_cfg=self.policy_cfg)
        self.max_corrupted_repeats = max_corrupted_repeats
        self.operator_review = bool(operator_review)
        self.journal = ClientJournal(journal_dir or "wam_journal")
        # the journal keeps its run id, so a resumed run gets the same rollout ids even if its
        # directory moved; an explicit run_id must match the journal's
        derived = "r" + hashlib.sha256(str(Path(self.journal.root).resolve()).encode()).hexdigest()[:10]
        self.run_id = self.journal.run_id(run_id or derived)
        if run_id and self.run_id != run_id:
            raise ValueError(f"run_id '{run_id}' differs from the journal's '{self.run_id}' in {self.journal.root}")
        self.client = WamClient(address, request_timeout=request_timeout, retries=retries,
                                server_public_key=server_public_key, client_secret_key=client_secret_key)
        self.executed = 0  # rollouts this env had the server execute (not from the journal or store)
        try:
            self.server = self.client.status()
            self._check_server(check_noise)
            self.operator = make_operator(operator, operator_script, operator_script_file)
            if self.operator.mode == "auto" and self.server.get("backend") != "sim":
                raise ValueError("operator=auto is for the sim twin only; on the robot use terminal or scripted")
            if heartbeat_address:
                from envs.hardware.client.client import HeartbeatMonitor
                hb = HeartbeatMonitor(heartbeat_address, server_public_key, client_secret_key)
                try:
                    beat = hb.wait(timeout=max(2.0, request_timeout))
                finally:
                    hb.close()
                if beat.get("server_id") != self.server.get("server_id"):
                    raise ProtocolMismatch("the heartbeat comes from another server than the request socket")
                for key in ("reward_threshold", "max_time_limit"):
                    if beat.get(key) != self.server.get(key):
                        raise ProtocolMismatch(f"the server's heartbeat says {key} = {beat.get(key)!r}, its status "
                                               f"{self.server.get(key)!r}: one of them is wrong, refusing it")
        except BaseException:
            self.client.close()
            raise
        set_episodic_specs(self, population, policy_cfg=self.policy_cfg)  # the same specs as JugglingEpisodicEnv

    @property
    def task_cfg(self) -> TaskConfig:
        return self._task_cfg

    def _check_server(self, check_noise: bool) -> None:
        s, tc = self.server, self._task_cfg
        if s.get("protocol_version") != P.PROTOCOL_VERSION:
            raise ProtocolMismatch(f"server protocol version {s.get('protocol_version')!r}, client {P.PROTOCOL_VERSION}")
        if tc.time_limit > float(s.get("max_time_limit", 0.0)) + 1e-9:
            raise ValueError(f"time_limit {tc.time_limit} s is more than the server allows ({s.get('max_time_limit')} s)")
        if abs(float(s.get("reward_threshold", -1)) - tc.reward_threshold) > 1e-12:
            raise ValueError(f"reward_threshold {tc.reward_threshold} m differs from the server's "
                             f"{s.get('reward_threshold')} m")
        if "time_limit" in s and abs(float(s["time_limit"]) - float(s.get("max_time_limit", -1))) > 1e-12:
            raise ProtocolMismatch(f"the server's backend time_limit {s['time_limit']} s differs from its "
                                   f"max_time_limit {s.get('max_time_limit')} s: it has two task configs")

        if s.get("backend") == "sim" and check_noise:
            ours = {k: float(v) for k, v in dataclasses.asdict(tc.noise).items()}
            theirs = s.get("noise") or {}
            diff = {k: (v, theirs.get(k)) for k, v in ours.items() if theirs.get(k) != v}
            if diff:
                raise ValueError(f"the sim twin's noise differs from this env's (field: (ours, server's)): {diff}; "
                                 "start the server with the same noise, or set check_noise=false")

    # ------------------------------------------------------------------ TorchRL
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return episodic_reset_output(self)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        arr = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        n = arr.shape[0]
        self._check_batch(arr, self._task_cfg.time_limit)
        seeds = np.arange(self._next_seed, self._next_seed + n, dtype=np.int64)
        self._next_seed += n
        rows = [self._rollout("train", arr[i], int(seeds[i]), self._task_cfg.time_limit) for i in range(n)]
        return episodic_step_output(self, {k: [r[k] for r in rows] for k in OBS_KEYS}, seeds)

    def _set_seed(self, seed: int | None) -> None:
        self._next_seed = 0 if seed is None else int(seed)

    def evaluate(self, theta, rollouts: int, seed: int = 0, duration: float | None = None) -> dict:
        """Rollouts of one theta on the robot (seeds seed .. seed + rollouts - 1), one after another.

        Returns numpy arrays of the metrics, as JugglingEpisodicEnv.evaluate. Does not advance
        the env's seed.
        """
        th = np.asarray(theta.detach().cpu() if torch.is_tensor(theta) else theta, dtype=np.float64).reshape(-1)
        if not isinstance(rollouts, int) or rollouts < 1:
            raise ValueError(f"rollouts must be an integer >= 1, got {rollouts!r}")
        tl = self._task_cfg.time_limit if duration is None else float(duration)
        self._check_batch(th[None], tl)
        rows = [self._rollout("eval", th, seed + k, tl) for k in range(rollouts)]
        out = {k: np.array([r[k] for r in rows], dtype=np.float64) for k in OBS_KEYS}
        out["steps"] = np.array([r["steps"] for r in rows], dtype=np.int64)
        noisy = not self._task_cfg.noise.is_zero
        out["seeds"] = np.arange(seed, seed + rollouts) if noisy else np.full(rollouts, -1)
        return out

    def close(self, *, raise_if_closed: bool = True):
        self.client.close()
        return super().close(raise_if_closed=raise_if_closed)

    # ------------------------------------------------------------------ rollouts
    def _check_batch(self, arr: np.ndarray, time_limit: float) -> None:
        """The client-side safety checks of every vector, before anything is sent."""
        if arr.ndim != 2 or arr.shape[1] != N_PARAMS:
            raise SafetyRejected("batch", {"check": "shape", "joint": None, "time": None,
                                           "message": f"theta batch must be [N, {N_PARAMS}], got {list(arr.shape)}"})
        for i in range(arr.shape[0]):
            try:
                self.checker.check_rollout(arr[i], time_limit)
            except Rejection as r:
                raise SafetyRejected(f"batch element {i} (client-side check)", r.to_dict()) from None

    def _rollout(self, kind: str, theta: np.ndarray, seed: int, time_limit: float) -> dict:
        """One rollout's metrics: attempts 0, 1, ... until one is valid. A corrupted attempt is
        repeated up to max_corrupted_repeats times; an attempt aborted in an earlier run (found
        in the journal) is skipped, so a resumed run does not replay the abort."""
        digest = P.params_digest(theta, seed, time_limit)
        reasons_seen = []
        attempt = 0
        while True:
            rid = P.rollout_id(self.run_id, kind, seed, digest, attempt)
            rec = self.journal.get(rid)
            if rec is None:
                rec = self._execute(rid, digest, theta, seed, time_limit, attempt)
            attempt += 1
            if rec["status"] == "ok":
                return rec["metrics"]
            if rec["status"] == "aborted":
                continue
            reasons_seen.append(f"attempt {attempt - 1}: {'; '.join(rec['reasons'])}")
            if len(reasons_seen) > self.max_corrupted_repeats:
                raise CorruptedTooOften(f"rollout seed {seed} stayed corrupted after {self.max_corrupted_repeats} "
                                        f"repeats with the same params: {' | '.join(reasons_seen)}")

    def _execute(self, rid: str, digest: str, theta, seed: int, time_limit: float, attempt: int) -> dict:
        self.operator.confirm_reset(rid, attempt)
        self.journal.note(event="operator_confirmed", rollout_id=rid, mode=self.operator.mode)
        try:
            rep = self.client.call("execute", rollout_id=rid, params=[float(x) for x in theta],
                                   seed=int(seed), time_limit=float(time_limit))
        except ServerError as e:
            raise RuntimeError(f"rollout {rid}: {e}") from None
        status, res = rep["status"], rep.get("result") or {}
        if status == "rejected":
            self.journal.note(event="rejected", rollout_id=rid, **(rep.get("error") or {}))
            raise SafetyRejected(f"rollout {rid} (server)", rep.get("error") or {})
        if status in ("aborted", "operator_abort"):
            self.journal.put({"rollout_id": rid, "digest": digest, "seed": seed, "attempt": attempt,
                              "status": "aborted", "reasons": [status], "metrics": None})
            self.journal.note(event=status, rollout_id=rid, **{k: v for k, v in res.items() if k == "during"})
            raise RolloutAborted(f"rollout {rid} was {status.replace('_', ' ')}ed on the robot side")
        if status not in ("ok", "corrupted"):
            raise ProtocolMismatch(f"unexpected status {status!r} for execute")
        if res.get("rollout_id") != rid or res.get("digest") != digest:
            raise ProtocolMismatch(f"the reply is for {res.get('rollout_id')}/{res.get('digest')}, not {rid}/{digest}")
        if res.get("time_limit") != time_limit:
            raise ProtocolMismatch(f"rollout {rid}: the server ran it with time_limit {res.get('time_limit')!r} s, "
                                   f"this env asked for {time_limit} s")
        if "reward_threshold" in res and res["reward_threshold"] != self._task_cfg.reward_threshold:
            raise ProtocolMismatch(f"rollout {rid}: the server scored it at reward_threshold "
                                   f"{res['reward_threshold']!r} m, this env uses {self._task_cfg.reward_threshold} m")
        track = Track.from_dict(res["mocap"])
        duration = juggling_duration(track, self._task_cfg.reward_threshold, time_limit)
        if duration != res["duration"]:
            raise ProtocolMismatch(f"rollout {rid}: the mocap frames give {duration} s, the server says "
                                   f"{res['duration']} s")
        if not res.get("replayed"):
            self.executed += 1
        reasons = list(res.get("reasons") or [])
        m = res["metrics"]
        metrics = {"duration": duration, "catches": float(m["catches"]), "peak_acc_g": float(m["peak_acc_g"]),
                   "torque_limit_fraction": float(m["torque_limit_fraction"]), "clips": float(m.get("clips", 0)),
                   "steps": int(len(res["logs"]["t"]))}
        if status == "ok" and self.operator_review:
            why = self.operator.review(rid, f"{duration:.2f} s of juggling, {int(m['catches'])} catches")
            if why:
                status, reasons = "corrupted", [f"operator: {why}"]
                # the server's store says so too (before the journal: a crash in between
                # replays the stored, now corrupted, reply and moves on to the next attempt)
                try:
                    self.client.call("mark_corrupted", rollout_id=rid, reason=why[:500])
                except ServerError as e:
                    raise RuntimeError(f"rollout {rid}: marking it corrupted on the server failed: {e}") from None
        rec = {"rollout_id": rid, "digest": digest, "kind": rid.split(":")[1], "seed": seed, "attempt": attempt,
               "status": status, "reasons": reasons, "metrics": metrics, "replayed": bool(res.get("replayed")),
               "server_id": res.get("server_id"), "moved_to_start": res.get("moved_to_start")}
        self.journal.put(rec, logs={"logs": res["logs"], "mocap": res["mocap"]})
        if status == "corrupted":
            self.journal.note(event="corrupted", rollout_id=rid, reasons=reasons)
        return rec
