"""PPO's Trainer: JugglingStepEnv + algos.ppo behind benchmark.train's one loop.

    python -m benchmark.train algo=ppo seed=0 updates=105 eval_every=5 [algo.mode=absolute] [algo.reference=hand_tuned]

One update = one batch of num_envs x steps_per_env frames (whole episodes: every batch starts
fresh episodes, `reset_at_each_iter`, and the cut at its end is a truncation that GAE
bootstraps), then PPO epochs on it. Before update u's batch the env's seed is set to
`benchmark.seeds.episode_seed(seed, u, 0)`, so the k-th episode started in update u has seed
episode_seed(seed, u, k) (sub-env b's first episode: k = b), and a resumed update repeats them
exactly. Evaluations run the deterministic policy (mean action) on `eval_rollouts` episodes with
the runner's evaluation seeds; after update 0 that is the initial policy (mean action 0: the
reference in residual mode).

Refused (benchmark.train names the key): rollouts_per_update, init.*, out_of_bounds; the env
must be the simulation (env=sim).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from algos.ppo import PPOAgent, PPOConfig
from benchmark.contract import RunSpec, TrainConfigError, Trainer, UpdateResult
from benchmark.seeds import episode_seed, eval_seed
from envs.stepwise import OBS_LAYOUT, JugglingStepEnv

SIM_TARGETS = ("envs.JugglingEpisodicEnv", "envs.episodic.JugglingEpisodicEnv")
_NOT_INIT = "PPO starts from mean action 0 around algo.reference (residual mode); its exploration is algo.init_std"


def make_env(pcfg: PPOConfig, run: RunSpec, batch: int, nominal_model: bool = False) -> JugglingStepEnv:
    """The step-based env of the run's env group; nominal_model: without env.model_noise (the
    evaluations run on the nominal model, as the episodic learners' do)."""
    env = run.env
    num_threads = pcfg.num_threads if pcfg.num_threads is not None else env.get("num_threads")
    return JugglingStepEnv(batch, control_hz=pcfg.control_hz, mode=pcfg.mode, reference=pcfg.reference,
                           residual_scale=pcfg.residual_scale, noise=run.noise, time_limit=env.get("time_limit"),
                           reward_threshold=env.get("reward_threshold"), num_threads=num_threads,
                           seed=episode_seed(pcfg.seed, 0, 0), physics=env.get("physics"),
                           model=env.get("model") or None, task=env.get("task") or None,
                           model_noise=None if nominal_model else env.get("model_noise"))


def evaluate_policy(agent: PPOAgent, env: JugglingStepEnv, episodes: int, seed: int) -> np.ndarray:
    """Durations of the deterministic (mean-action) policy's first episode in each of the env's
    sub-envs (batch >= episodes), with seeds seed, seed + 1, ..."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    durations = []
    b = env.batch_size[0]
    env.set_seed(seed)
    if b < episodes:
        raise ValueError(f"evaluate_policy needs an env of batch >= episodes ({episodes}), got {b}")
    while len(durations) < episodes:
        td = env.reset()
        done = np.zeros(b, dtype=bool)
        final = np.zeros(b)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(env.max_steps):
                td = agent.policy(td)
                # finished sub-envs step on with their last action ignored: hold them at zero
                out = env.step(td)
                nxt = out["next"]
                d = nxt["done"].numpy()[:, 0]
                newly = d & ~done
                final[newly] = nxt["duration"].numpy()[newly, 0]
                done |= d
                if done.all():
                    break
                # restart finished sub-envs (their new episodes are not counted)
                if d.any():
                    nxt = nxt.clone()
                    nxt["_reset"] = nxt["done"]
                    td = env.reset(nxt)
                else:
                    td = nxt
        durations.extend(final[: episodes - len(durations)].tolist())
    return np.asarray(durations)


def _episode_records(batch, update: int, first_episode: int, exp0: float, period: float, max_steps: int) -> list[dict]:
    """One record per episode that ended in the [B, T] batch, ordered by end time, then env.

    rollouts.jsonl, one line per episode: update, episode (index in the run), index (in the update,
    by end time), env, seed, duration (s juggled), steps, complete (ended by a drop or the time
    limit, not by the end of the batch), terminated, experience_seconds (simulated seconds of all
    envs up to the episode's end, cumulative over the run). Experience time is simulated robot
    motion: frames / control_hz summed over all envs, the axis shared with the episodic learners
    (whose experience is the sum of their rollouts' durations). summary.json's learner_metrics:
    frames, juggling_seconds, final_eval_durations, final_train_mean_duration, train_curve (per
    update: mean / median duration of the complete episodes, fraction at the limit).
    """
    nxt = batch["next"]
    done = nxt["done"][..., 0].numpy()
    terminated = nxt["terminated"][..., 0].numpy()
    steps = np.rint(nxt["observation"][..., OBS_LAYOUT["time"].start].double().numpy() * max_steps).astype(np.int64)
    durations = nxt["duration"][..., 0].numpy()
    seeds = nxt["seed"][..., 0].numpy()
    # env.model_noise: the episode's drawn model ("model" keys [B, T, width]; absent without it)
    model = {k: nxt["model", k].numpy() for k in nxt["model"].keys()} if "model" in nxt.keys() else None
    b_idx, j_idx = np.nonzero(done)
    order = np.lexsort((b_idx, j_idx))
    n_envs = done.shape[0]
    records = []
    for i, o in enumerate(order):
        b, j = int(b_idx[o]), int(j_idx[o])
        # complete: ended by a drop or the time limit; otherwise cut by the end of the batch
        complete = bool(terminated[b, j]) or int(steps[b, j]) >= max_steps
        records.append({"update": update, "episode": first_episode + i, "index": i, "env": b,
                        "seed": int(seeds[b, j]), "duration": float(durations[b, j]), "steps": int(steps[b, j]),
                        "complete": complete, "terminated": bool(terminated[b, j]),
                        **({} if model is None else {"model": {
                            k: (v[b, j].tolist() if v.shape[-1] > 1 else float(v[b, j, 0])) for k, v in model.items()}}),
                        "experience_seconds": exp0 + (j + 1) * n_envs * period})
    return records


class PPOTrainer(Trainer):
    """PPO (algos.ppo) on the step-based env; its config is algo.* (algos.ppo.PPOConfig)."""

    unsupported = {
        "rollouts_per_update": "PPO's batch is algo.num_envs x algo.steps_per_env frames",
        "init.policy": _NOT_INIT, "init.std_rad": _NOT_INIT, "init.std_s": _NOT_INIT, "init.std": _NOT_INIT,
        "out_of_bounds": "PPO's actions are squashed into the action bounds (TanhNormal)",
    }

    def __init__(self, run: RunSpec):
        target = run.env.get("_target_")
        if target not in SIM_TARGETS:
            raise TrainConfigError(f"env._target_ = {target!r}: algo=ppo runs on the simulation only (env=sim, "
                                   f"_target_ one of {list(SIM_TARGETS)})")
        self.run = run
        self.pcfg = pcfg = PPOConfig(**run.algo_config)
        torch.manual_seed(pcfg.seed)
        # one torch thread: the networks are tiny and MuJoCo's C threads do the parallel work; intra-op
        # threads competing with them slow an update several times
        torch.set_num_threads(1)
        self.env = make_env(pcfg, run, pcfg.num_envs)
        self.eval_env = make_env(pcfg, run, run.eval_rollouts, nominal_model=True)
        self.agent = PPOAgent(self.env.observation_spec, self.env.action_spec_unbatched, pcfg)
        self.time_limit = float(self.env.task_cfg.time_limit)
        self.num_threads = self.env.core.num_threads
        self.period = 1.0 / pcfg.control_hz
        self.counters = {"episodes": 0, "frames": 0, "experience_seconds": 0.0, "juggling_seconds": 0.0,
                         "history": []}
        self.last_eval: list[float] = []
        self._collector = None
        self._batches = None
        self._update = 0

    def _before_batch(self) -> None:  # this update's episode seeds: a resumed update repeats them exactly
        self.env.set_seed(episode_seed(self.pcfg.seed, self._update, 0))

    def learn(self, update: int, log) -> UpdateResult:
        if self._batches is None:  # built at the first update of this process (after a resume: the rest)
            from torchrl.collectors import Collector

            fpb = self.pcfg.frames_per_batch
            self._collector = Collector(self.env, self.agent.policy, frames_per_batch=fpb,
                                        total_frames=fpb * (self.run.updates - update + 1), reset_at_each_iter=True,
                                        set_truncated=True, split_trajs=False, pre_collect_hook=self._before_batch,
                                        auto_register_policy_transforms=False)
            self._batches = iter(self._collector)
        self._update = update
        batch = next(self._batches)
        c = self.counters
        self.agent.fit_normalizer(batch)
        exp0 = c["experience_seconds"]
        records = _episode_records(batch, update, c["episodes"], exp0, self.period, self.env.max_steps)
        frames = batch.numel()
        c["episodes"] += len(records)
        c["frames"] += frames
        c["experience_seconds"] = exp0 + frames * self.period
        c["juggling_seconds"] += float(batch["next", "reward"].double().sum())
        log.rollouts(records)
        comp = np.array([r["duration"] for r in records if r["complete"]])
        losses = self.agent.update(batch)
        self._collector.update_policy_weights_()
        cap = self.time_limit - 1e-9
        row = {"update": update, "experience_seconds": c["experience_seconds"], "episodes": c["episodes"],
               "complete_episodes": int(comp.size),
               "mean_duration": float(comp.mean()) if comp.size else float("nan"),
               "median_duration": float(np.median(comp)) if comp.size else float("nan"),
               "at_limit_fraction": float((comp >= cap).mean()) if comp.size else 0.0, **losses}
        c["history"].append(row)
        return UpdateResult(
            rollouts=len(records), experience_seconds=frames * self.period,
            scalars={"charts/mean_duration": row["mean_duration"], "charts/at_limit_fraction": row["at_limit_fraction"],
                     "charts/episodes": c["episodes"], **{f"losses/{k}": v for k, v in losses.items()}},
            progress={"episode_mean_s": f"{row['mean_duration']:.2f}", "approx_kl": f"{losses['kl_approx']:.2g}"})

    def evaluate(self, update: int) -> np.ndarray:
        d = evaluate_policy(self.agent, self.eval_env, self.run.eval_rollouts, eval_seed(self.pcfg.seed, update))
        self.last_eval = d.tolist()
        return d

    def state_dict(self) -> dict[str, Any]:
        return {"agent": self.agent.state_dict(), "counters": self.counters, "last_eval": self.last_eval,
                "torch_rng": torch.get_rng_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])
        self.counters = state["counters"]
        self.last_eval = state["last_eval"]
        torch.set_rng_state(state["torch_rng"])

    def summary_fields(self) -> dict[str, Any]:
        h = self.counters["history"]
        return {"init_policy": None, "init": None, "clipped_samples": 0, "final_mean": None,
                "physics": self.env.physics, "learner_metrics": {
            "frames": self.counters["frames"], "juggling_seconds": self.counters["juggling_seconds"],
            "final_eval_durations": self.last_eval,
            "final_train_mean_duration": h[-1]["mean_duration"] if h else None,
            "train_curve": [{k: r[k] for k in ("update", "experience_seconds", "mean_duration", "median_duration",
                                               "at_limit_fraction", "complete_episodes")} for r in h]}}

    def close(self) -> None:
        if self._collector is not None:
            self._collector.shutdown()
        self.env.close()
        self.eval_env.close()
