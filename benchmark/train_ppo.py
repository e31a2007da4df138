"""The PPO loop: JugglingStepEnv + algos.ppo + RunLog, on the episodic learners' axes.

Through the runner (it dispatches here for algo=ppo):
    python -m benchmark.train algo=ppo seed=0 updates=105 [algo.mode=absolute] [algo.reference=hand_tuned]
Standalone (the same run; key=value overrides of the run config and of algo.*):
    python -m benchmark.train_ppo run_dir=outputs/ppo/seed0 seed=0 updates=2 algo.mode=residual
The study table from finished run dirs:
    python -m benchmark.train_ppo aggregate study_dir=outputs/ppo_study out=results/ppo ereps=[dir,...]

One update = one batch of num_envs x steps_per_env frames (whole episodes: every batch starts
fresh episodes, `reset_at_each_iter`, and the cut at its end is a truncation that GAE
bootstraps), then PPO epochs on it. Updates are numbered 1..updates as in benchmark.train.
Seeds are a function of (run seed, update, index) only: before update u's batch the env's seed is
set to `rollout_seed(seed, u, 0)`, so the k-th episode started in update u has seed
rollout_seed(seed, u, k) (sub-env b's first episode: k = b), and a resumed update repeats them
exactly. The deterministic policy (mean action) is evaluated on `eval_rollouts` episodes with
benchmark.train's evaluation seeds after update 0 (the initial policy: mean action 0, i.e. the
reference in residual mode), every `eval_every` updates and after the last.

Logged:
  rollouts.jsonl  one line per episode: update, episode (index in the run), index (in the update,
                  by end time), env, seed, duration (s juggled), steps, complete (ended by a drop
                  or the time limit, not by the end of the batch), terminated, experience_seconds
                  (simulated seconds of all envs up to the episode's end, cumulative over the run)
  TensorBoard     losses/*, charts/mean_duration (complete episodes), charts/experience_seconds,
                  eval/mean_policy_duration ...
  checkpoints     one per update (networks, optimiser, counters, history, torch RNG state)
  summary.json    algo, seed, rollouts_used (episodes), first_success_update (first evaluation in
                  which every episode reached the time limit), final_mean_duration (last
                  evaluation), experience_seconds, + eval_curve, train_curve, config
  timing.json     wall clock (kept out of summary.json so that it is reproducible)
Experience time is simulated robot motion: frames / control_hz summed over all envs, the axis
shared with the episodic learners (whose experience is the sum of their rollouts' durations).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from algos.ppo import PPOAgent, PPOConfig
from algos.validation import ConfigError
from benchmark.runlog import RunLog, to_jsonable
from envs.stepwise import OBS_LAYOUT, JugglingStepEnv

CRASH_ENV = "BENCH_CRASH_AFTER_UPDATE"  # as benchmark.train

# learning episodes' seeds: past every seed the episodic runner uses ((seed * 1e4 + u) * 1e3 + i)
SEED_OFFSET = 10**12
SEED_STRIDE_RUN = 10**9
SEED_STRIDE_UPDATE = 10**5  # seeds per update, more than any batch can use


def rollout_seed(seed: int, update: int, index: int) -> int:
    """Seed of learning episode `index` (in start order) of update `update` (1-based) in run `seed`."""
    return SEED_OFFSET + int(seed) * SEED_STRIDE_RUN + int(update) * SEED_STRIDE_UPDATE + int(index)


def eval_seed(seed: int, update: int) -> int:
    """First seed of the evaluations after update `update` (0: the initial policy), as benchmark.train."""
    from benchmark.train import eval_seed as runner_eval_seed

    return runner_eval_seed(int(seed), int(update))


def _plain(cfg: Any) -> Any:
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(cfg, (DictConfig, ListConfig)):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return cfg


def ppo_config(cfg: dict) -> PPOConfig:
    algo = dict(_plain(cfg.get("algo", {})) or {})
    algo.pop("name", None)
    algo["seed"] = int(cfg.get("seed", 0))
    allowed = [f.name for f in dataclasses.fields(PPOConfig)]
    unknown = sorted(k for k in algo if k not in allowed)
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown} for learner 'ppo'; allowed keys: {allowed}")
    return PPOConfig(**algo)


def _env_settings(cfg: dict) -> dict:
    """time_limit / reward_threshold / num_threads from the env group; PPO runs in simulation only."""
    env = dict(_plain(cfg.get("env", {})) or {})
    target = env.get("_target_", "envs.JugglingEpisodicEnv")
    if target not in ("envs.JugglingEpisodicEnv", "envs.episodic.JugglingEpisodicEnv"):
        raise ValueError(f"algo=ppo runs on the simulation only (env=sim), got env._target_ = {target}")
    return {k: env[k] for k in ("time_limit", "reward_threshold", "num_threads") if env.get(k) is not None}


def _noise(cfg: dict):
    noise = _plain(cfg.get("noise", "default"))
    if isinstance(noise, dict):
        noise = {k: v for k, v in noise.items() if k != "name"}
    return noise


def envs_fingerprint() -> str:
    """sha256 of the envs package's code and data (the simulation a result was measured on)."""
    import hashlib

    root = Path(__file__).resolve().parents[1] / "envs"
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix in (".py", ".json", ".xml") and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def make_env(pcfg: PPOConfig, cfg: dict, batch: int | None = None) -> JugglingStepEnv:
    settings = _env_settings(cfg)
    num_threads = pcfg.num_threads if pcfg.num_threads is not None else settings.get("num_threads")
    return JugglingStepEnv(batch or pcfg.num_envs, control_hz=pcfg.control_hz, mode=pcfg.mode,
                           reference=pcfg.reference, residual_scale=pcfg.residual_scale, noise=_noise(cfg),
                           time_limit=settings.get("time_limit"), reward_threshold=settings.get("reward_threshold"),
                           num_threads=num_threads, seed=rollout_seed(pcfg.seed, 0, 0))


def evaluate_policy(agent: PPOAgent, env: JugglingStepEnv, episodes: int, seed: int) -> np.ndarray:
    """Durations of the deterministic (mean-action) policy's first episode in each of the env's
    sub-envs (batch >= episodes), with seeds seed, seed + 1, ..."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    durations = []
    core = env.core
    b = env.batch_size[0]
    core.next_seed = seed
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
    """One record per episode that ended in the [B, T] batch, ordered by end time, then env."""
    nxt = batch["next"]
    done = nxt["done"][..., 0].numpy()
    terminated = nxt["terminated"][..., 0].numpy()
    steps = np.rint(nxt["observation"][..., OBS_LAYOUT["time"].start].double().numpy() * max_steps).astype(np.int64)
    durations = nxt["duration"][..., 0].numpy()
    seeds = nxt["seed"][..., 0].numpy()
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
                        "experience_seconds": exp0 + (j + 1) * n_envs * period})
    return records


def run(cfg, run_dir, log: RunLog) -> dict:
    """Train PPO for cfg.updates iterations; returns the summary (also written to summary.json)."""
    t_start = time.time()
    cfg = _plain(cfg)
    pcfg = ppo_config(cfg)
    updates = int(cfg.get("updates", 20))
    if updates < 1:
        raise ValueError(f"updates must be an integer >= 1, got {updates}")
    eval_rollouts = int(cfg.get("eval_rollouts", 10))
    seed = pcfg.seed
    torch.manual_seed(seed)
    # one torch thread: the networks are tiny and MuJoCo's C threads do the parallel work; two
    # intra-op threads competing with them made a PPO update 8x slower on this 2-core machine
    torch.set_num_threads(1)
    env = make_env(pcfg, cfg)
    eval_env = make_env(pcfg, cfg, batch=eval_rollouts) if eval_rollouts > 0 else None
    agent = PPOAgent(env.observation_spec, env.action_spec_unbatched, pcfg)
    period = 1.0 / pcfg.control_hz
    max_steps = env.max_steps
    time_limit = env.task_cfg.time_limit
    state = {"episodes": 0, "frames": 0, "experience_seconds": 0.0, "juggling_seconds": 0.0,
             "wall_seconds": 0.0, "history": [], "evals": []}
    state["envs_sha256"] = envs_fingerprint()  # at the start of the run (kept across a resume)
    start = 1
    ckpt = log.load_checkpoint()
    if ckpt is not None:
        last, saved = ckpt
        agent.load_state_dict(saved["agent"])
        state = saved["counters"]
        torch.set_rng_state(saved["torch_rng"])
        start = last + 1

    def evaluate(update: int) -> dict:
        d = evaluate_policy(agent, eval_env, eval_rollouts, eval_seed(seed, update))
        ev = {"update": update, "experience_seconds": state["experience_seconds"],
              "mean_duration": float(d.mean()), "success_fraction": float((d >= time_limit - 1e-9).mean()),
              "success": bool((d >= time_limit - 1e-9).all()), "durations": d.tolist()}
        state["evals"].append(ev)
        log.scalars(update, {"eval/mean_policy_duration": ev["mean_duration"],
                             "eval/mean_policy_success_fraction": ev["success_fraction"]})
        return ev

    if start == 1 and eval_env is not None:
        evaluate(0)  # the initial policy (mean action 0: the reference in residual mode)

    from torchrl.collectors import Collector

    next_update = [start]

    def before_batch():  # this update's episode seeds: a resumed update repeats them exactly
        env.set_seed(rollout_seed(seed, next_update[0], 0))

    collector = None
    if updates >= start:
        collector = Collector(env, agent.policy, frames_per_batch=pcfg.frames_per_batch,
                              total_frames=pcfg.frames_per_batch * (updates - start + 1), reset_at_each_iter=True,
                              set_truncated=True, split_trajs=False, pre_collect_hook=before_batch,
                              auto_register_policy_transforms=False)
    t_wall = time.time()
    for batch in (collector if collector is not None else []):
        update = next_update[0]
        agent.fit_normalizer(batch)
        exp0 = state["experience_seconds"]
        records = _episode_records(batch, update, state["episodes"], exp0, period, max_steps)
        frames = batch.numel()
        state["episodes"] += len(records)
        state["frames"] += frames
        state["experience_seconds"] = exp0 + frames * period
        state["juggling_seconds"] += float(batch["next", "reward"].double().sum())
        log.rollouts(records)
        comp = np.array([r["duration"] for r in records if r["complete"]])
        losses = agent.update(batch)
        collector.update_policy_weights_()
        row = {"update": update, "experience_seconds": state["experience_seconds"], "episodes": state["episodes"],
               "complete_episodes": int(comp.size),
               "mean_duration": float(comp.mean()) if comp.size else float("nan"),
               "median_duration": float(np.median(comp)) if comp.size else float("nan"),
               "at_limit_fraction": float((comp >= time_limit - 1e-9).mean()) if comp.size else 0.0, **losses}
        state["history"].append(row)
        log.scalars(update, {"charts/mean_duration": row["mean_duration"],
                             "charts/at_limit_fraction": row["at_limit_fraction"],
                             "charts/experience_seconds": state["experience_seconds"],
                             "charts/episodes": state["episodes"],
                             **{f"losses/{k}": v for k, v in losses.items()}})
        ev = None
        if eval_env is not None and (update % pcfg.eval_every == 0 or update == updates):
            ev = evaluate(update)
        state["wall_seconds"] += time.time() - t_wall
        t_wall = time.time()
        log.save_checkpoint(update, {"agent": agent.state_dict(), "counters": state,
                                     "torch_rng": torch.get_rng_state()})
        if cfg.get("progress", False):
            msg = f" | policy {ev['mean_duration']:.2f} s" if ev else ""
            print(f"[ppo] update {update}/{updates}  exp {state['experience_seconds']:.0f} s  episodes "
                  f"{row['mean_duration']:.3f} s (at limit {row['at_limit_fraction']:.2f}){msg}  "
                  f"kl {losses['kl_approx']:.2g}", flush=True)
        next_update[0] = update + 1
        if os.environ.get(CRASH_ENV) == str(update):
            os._exit(75)  # tests: a simulated kill right after this update's checkpoint
    if collector is not None:
        collector.shutdown()
    env.close()
    if eval_env is not None:
        eval_env.close()
    evals, history = state["evals"], state["history"]
    first = next((e["update"] for e in evals if e["success"]), None)
    final = evals[-1] if evals else None
    summary = {
        "algo": "ppo", "seed": seed, "mode": pcfg.mode,
        "reference": pcfg.reference if pcfg.mode == "residual" else None,
        "rollouts_used": state["episodes"], "updates": updates,
        "first_success_update": first,
        "final_mean_duration": final["mean_duration"] if final else (history[-1]["mean_duration"] if history else None),
        "final_success_fraction": final["success_fraction"] if final else None,
        "final_eval_durations": final["durations"] if final else [],
        "final_train_mean_duration": history[-1]["mean_duration"] if history else None,
        "experience_seconds": state["experience_seconds"], "juggling_seconds": state["juggling_seconds"],
        "frames": state["frames"], "eval_rollouts": eval_rollouts, "time_limit": time_limit,
        "config": dataclasses.asdict(pcfg), "noise": _noise(cfg), "envs_sha256": state.get("envs_sha256"),
        "train_curve": [{k: r[k] for k in ("update", "experience_seconds", "mean_duration", "median_duration",
                                           "at_limit_fraction", "complete_episodes")} for r in history],
        "eval_curve": [{k: e[k] for k in ("update", "experience_seconds", "mean_duration", "success_fraction")}
                       for e in evals],
    }
    summary = to_jsonable(summary)  # nan (no complete episode in an update) -> None, as summary.json
    log.write_summary(summary)
    log.write_json("timing.json", {"wall_seconds_updates": state["wall_seconds"],
                                   "wall_seconds_this_process": time.time() - t_start,
                                   "resumed_from_update": log.resumed_from, "num_threads": env.core.num_threads})
    return summary


def _ereps_curve(run_dir: Path) -> dict:
    """An episodic run's mean-policy evaluations against its cumulative experience (s)."""
    summary = json.loads((run_dir / "summary.json").read_text())
    exp = {0: 0.0}
    for line in (run_dir / "rollouts.jsonl").read_text().splitlines():
        r = json.loads(line)
        exp[r["update"]] = exp.get(r["update"], 0.0) + r["duration"]
    cum, total = [], 0.0
    for u in range(len(summary["mean_policy_duration_per_update"])):
        total += exp.get(u, 0.0) if u > 0 else 0.0
        cum.append(total)
    return {"algo": summary["algo"], "seed": summary["seed"], "experience_seconds": summary["experience_seconds"],
            "final_mean_duration": summary["final_mean_duration"],
            "first_success_update": summary["first_success_update"],
            "eval_curve": [{"update": u, "experience_seconds": e, "mean_duration": d}
                           for u, (e, d) in enumerate(zip(cum, summary["mean_policy_duration_per_update"]))]}


def _git_head() -> str | None:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _across_seeds(curves: list[list[dict]], key: str = "mean_duration") -> list[dict]:
    """Mean / min / max over seeds of curves sampled at the same updates."""
    by_update: dict[int, list[tuple[float, float]]] = {}
    for c in curves:
        for p in c:
            if p.get(key) is not None:
                by_update.setdefault(p["update"], []).append((p["experience_seconds"], p[key]))
    out = []
    for u in sorted(by_update):
        e = np.array([x[0] for x in by_update[u]])
        v = np.array([x[1] for x in by_update[u]])
        out.append({"update": u, "experience_seconds": float(e.mean()), "seeds": int(v.size), key: float(v.mean()),
                    f"min_{key}": float(v.min()), f"max_{key}": float(v.max())})
    return out


def aggregate(study_dir: str | Path, out_dir: str | Path, ereps_dirs: list[str | Path] = (),
              command: str = "", note: str = "") -> dict:
    """results/ppo/study.json (duration against experience time per mode, across seeds, beside
    eREPS) and results/ppo/summaries/<mode>_seed<k>.json (each run's summary) from finished run dirs."""
    from benchmark.common import machine

    study_dir, out_dir = Path(study_dir), Path(out_dir)
    (out_dir / "summaries").mkdir(parents=True, exist_ok=True)
    runs = []
    for path in sorted(study_dir.glob("*/seed*/summary.json")):
        s = json.loads(path.read_text())
        timing = json.loads((path.parent / "timing.json").read_text()) if (path.parent / "timing.json").exists() else {}
        s["wall_seconds"] = timing.get("wall_seconds_updates")
        (out_dir / "summaries" / f"{s['mode']}_seed{s['seed']}.json").write_text(json.dumps(s, indent=1) + "\n")
        runs.append(s)
    modes = {}
    for mode in sorted({r["mode"] for r in runs}):
        rs = [r for r in runs if r["mode"] == mode]
        modes[mode] = {
            "seeds": [r["seed"] for r in rs], "reference": rs[0]["reference"], "updates": rs[0]["updates"],
            "experience_seconds_per_run": [r["experience_seconds"] for r in rs],
            "final_mean_duration_per_seed": [r["final_mean_duration"] for r in rs],
            "final_mean_duration": float(np.mean([r["final_mean_duration"] for r in rs])),
            "first_success_update_per_seed": [r["first_success_update"] for r in rs],
            "best_eval_mean_duration_per_seed": [max(e["mean_duration"] for e in r["eval_curve"]) for r in rs],
            "initial_eval_mean_duration_per_seed": [r["eval_curve"][0]["mean_duration"] for r in rs],
            "episodes_per_run": [r["rollouts_used"] for r in rs],
            "wall_seconds_per_run": [r["wall_seconds"] for r in rs],
            "envs_sha256_per_seed": [r.get("envs_sha256") for r in rs],
            "eval_curve": _across_seeds([r["eval_curve"] for r in rs]),
            "train_curve": _across_seeds([r["train_curve"] for r in rs]),
        }
    ereps = [_ereps_curve(Path(d)) for d in ereps_dirs]
    doc = {
        "command": command, "machine": machine(), "note": note,
        "study_script": "results/ppo/run_study.sh", "commit_at_aggregation": _git_head(),
        "what": ("PPO on the step env (envs.stepwise, 50 Hz, B = 32) in both action modes; eval_curve: the "
                 "deterministic policy's mean juggling duration over eval_rollouts episodes (the runner's "
                 "evaluation seeds) against simulated experience; train_curve: mean duration of the "
                 "complete training episodes of each update. Episodes are cut at 10 s."),
        "budget": {"experience_seconds_per_run": runs[0]["experience_seconds"] if runs else None,
                   "thesis_ereps_experience_seconds": 56 * 60,
                   "note": "10 x the thesis's 56 min of eREPS experience on the robot; the thesis protocol "
                           "budget taken as 500 rollouts x 10 s would be 5000 s (10 x = 50000 s)"},
        "modes": modes,
        "ereps_reference": {
            "runs": ereps,
            "eval_curve": _across_seeds([e["eval_curve"] for e in ereps]) if ereps else [],
            "experience_seconds_mean": float(np.mean([e["experience_seconds"] for e in ereps])) if ereps else None,
            "final_mean_duration": float(np.mean([e["final_mean_duration"] for e in ereps])) if ereps else None,
        },
    }
    (out_dir / "study.json").write_text(json.dumps(to_jsonable(doc), indent=1) + "\n")
    return doc


def _parse_overrides(argv: list[str]) -> dict:
    """key=value pairs (values parsed as YAML) into a nested dict; dotted keys nest."""
    import yaml

    out: dict = {}
    for arg in argv:
        if "=" not in arg:
            raise ValueError(f"arguments must be key=value, got '{arg}'")
        key, value = arg.split("=", 1)
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(value)
    return out


def main(argv: list[str] | None = None) -> dict:
    """Standalone: python -m benchmark.train_ppo run_dir=DIR seed=0 updates=2 noise=default algo.mode=absolute
    Study table: python -m benchmark.train_ppo aggregate study_dir=outputs/ppo_study out=results/ppo [ereps=[dir,...]]"""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "aggregate":
        a = _parse_overrides(argv[1:])
        ereps = a.get("ereps") or []
        doc = aggregate(a.get("study_dir", "outputs/ppo_study"), a.get("out", "results/ppo"),
                        ereps if isinstance(ereps, list) else [ereps],
                        command="python -m benchmark.train_ppo " + " ".join(argv), note=str(a.get("note", "")))
        print(json.dumps({m: {k: v[k] for k in ("seeds", "final_mean_duration_per_seed", "first_success_update_per_seed")}
                          for m, v in doc["modes"].items()}, indent=1))
        return doc
    args = _parse_overrides(argv)
    run_dir = args.pop("run_dir", None)
    if run_dir is None:
        raise ValueError("run_dir=DIR is required")
    noise = args.pop("noise", "default")
    if isinstance(noise, str):
        from envs.config import NOISE_PRESETS

        if noise not in NOISE_PRESETS:
            raise ValueError(f"noise must be one of {sorted(NOISE_PRESETS)} or a dict, got '{noise}'")
        noise = dataclasses.asdict(NOISE_PRESETS[noise])
    cfg = {"seed": 0, "updates": 20, "eval_rollouts": 10, "resume": False, "progress": True,
           "env": {"_target_": "envs.JugglingEpisodicEnv"}, "algo": {"name": "ppo"}, "noise": noise}
    for k, v in args.items():
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            cfg[k].update(v)
        else:
            cfg[k] = v
    with RunLog(Path(run_dir), resume=bool(cfg["resume"])) as log:
        summary = run(cfg, run_dir, log)
    print({k: summary[k] for k in ("algo", "seed", "mode", "rollouts_used", "final_mean_duration",
                                   "experience_seconds")})
    return summary


if __name__ == "__main__":
    main()
