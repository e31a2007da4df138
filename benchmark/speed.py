"""Speed of the episodic env against raw MuJoCo and against per-step dm_control, in one run.

    python -m benchmark.speed                     # writes results/speed.json, prints a table
    python -m benchmark.speed threads=[1] repeats=1 stepwise_rollouts=2 out=/tmp/speed.json

For a batch of `population` vectors near `hand_tuned()` (noise on), `duration` s each:
  (a) env        JugglingEpisodicEnv.step: one rollout per vector, early stop at a drop.
  (a_full)       the same simulator with early stopping off: every rollout runs `duration` s, so
                 a_full / raw is the env's pure overhead (controls, chunking, metrics).
  (b) raw        one mujoco.rollout call on the same model, initial states and control sequences,
                 the same threads: the limit on this machine (always the full `duration`).
  (c) stepwise   the dm_control task stepped one control step at a time through TorchRL's
                 DMControlWrapper (what a user would otherwise write), for `stepwise_rollouts` of
                 the batch's set-ups, stopping at the drop like (a).
Figures: rollouts per second and simulated seconds per wall second. `ratio_vs_raw` is a/b in
rollouts per second (what a learner waits for); `ratio_vs_raw_full_length` is a_full/b in
simulated seconds per second; `ratio_vs_stepwise` is a/c in simulated seconds per second.
"""

from __future__ import annotations

import importlib
import time

import hydra
import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from benchmark.common import machine, noise_choice, output_path, write_json
from envs.config import task_config
from envs.episodic import JugglingEpisodicEnv
from envs.juggling import load
from envs.policies import hand_tuned
from envs.policy import LOWER, UPPER, control_sequence
from envs.simulate import Simulator


def batch(population: int, perturbation: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = hand_tuned().numpy()[None] + perturbation * rng.standard_normal((population, len(LOWER)))
    return np.clip(x, LOWER, UPPER)


def timed(fn) -> tuple[float, object]:
    """(wall seconds, result) of one call."""
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def measure_episodic(thetas, seeds, duration, noise, threads, repeats) -> dict:
    n = len(thetas)
    env = JugglingEpisodicEnv(population=n, noise=noise, time_limit=duration, num_threads=threads)
    sim = env.sim
    action = TensorDict({"action": torch.as_tensor(thetas)}, batch_size=[n])

    def run_env():
        env.set_seed(int(seeds[0]))
        return env.step(action.clone())

    def run_full():
        return sim.rollout(thetas, seeds=list(seeds), early_stop=False)

    # raw: the same initial states and control sequences, precomputed outside the timing
    n_steps = int(round(duration / sim.dt))
    states = np.stack([sim.initial_state(int(s)) for s in seeds])
    ctrl = np.stack([control_sequence(th, n_steps, sim.dt, sim.policy_cfg, warn=False)[0] for th in thetas])
    model = sim.model
    datas = [mujoco.MjData(model) for _ in range(threads)]
    runner = mj_rollout.Rollout(nthread=threads) if threads > 1 else None

    def run_raw():
        if runner is None:
            return mj_rollout.rollout(model, datas[0], states, ctrl)
        return runner.rollout([model] * n, datas, states, ctrl)

    run_env()  # warm-up (caches the ball's rest offset, allocates)
    t_env = t_full = t_raw = float("inf")
    out_env = None
    for _ in range(repeats):  # interleaved, so that a noisy neighbour hits all three alike
        t, out_env = timed(run_env)
        t_env = min(t_env, t)
        t_full = min(t_full, timed(run_full)[0])
        t_raw = min(t_raw, timed(run_raw)[0])
    if runner is not None:
        runner.close()
    env.close()
    durations = out_env["next", "reward"].squeeze(-1).numpy()
    sim_env = float(durations.sum())
    full = n * duration
    return {
        "threads": threads, "rollouts": n, "mean_duration": float(durations.mean()),
        "env": {"seconds": t_env, "rollouts_per_s": n / t_env, "sim_s_per_s": sim_env / t_env},
        "env_full_length": {"seconds": t_full, "rollouts_per_s": n / t_full, "sim_s_per_s": full / t_full},
        "raw": {"seconds": t_raw, "rollouts_per_s": n / t_raw, "sim_s_per_s": full / t_raw},
        "ratio_vs_raw": t_raw / t_env,
        "ratio_vs_raw_full_length": t_raw / t_full,
        "durations": durations.tolist(),
    }


def measure_stepwise_dmcontrol(thetas, seeds, duration, noise, rollouts) -> dict:
    """Each rollout stepped one control step at a time through TorchRL's DMControlWrapper."""
    from torchrl.envs.libs.dm_control import DMControlWrapper
    from torchrl.envs.utils import step_mdp

    dm = load(task_cfg=task_config(noise=noise, time_limit=duration))
    env = DMControlWrapper(dm)
    dt = float(dm.physics.model.opt.timestep)
    n_steps = int(round(duration / dt))
    total_sim, durations = 0.0, []
    t0 = time.perf_counter()
    for th, seed in zip(thetas[:rollouts], seeds[:rollouts]):
        ctrl, _ = control_sequence(th, n_steps, dt, warn=False)
        ctrl_t = torch.as_tensor(ctrl, dtype=env.action_spec.dtype)
        dm.task.episode_seed = int(seed)
        td = env.reset()
        reward = 0.0
        for k in range(n_steps):
            td["action"] = ctrl_t[k]
            td = env.step(td)
            done = bool(td["next", "done"])
            # the thesis reward: 1 per control step while both balls are above the threshold
            reward += float(td["next", "reward"])
            if done:
                break
            td = step_mdp(td)
        durations.append(reward * dt)
        total_sim += (k + 1) * dt
    wall = time.perf_counter() - t0
    env.close()
    return {"rollouts": rollouts, "seconds": wall, "rollouts_per_s": rollouts / wall,
            "sim_s_per_s": total_sim / wall, "durations": durations}


def run(cfg: DictConfig) -> dict:
    noise, noise_name = noise_choice(cfg)
    thetas = batch(cfg.population, cfg.perturbation, cfg.seed)
    seeds = np.arange(cfg.seed, cfg.seed + cfg.population)
    result = {"command": "python -m benchmark.speed", "config": OmegaConf.to_container(cfg, resolve=True),
              "machine": machine(), "noise": noise_name, "episodic": {}}
    stepwise = measure_stepwise_dmcontrol(thetas, seeds, cfg.duration, noise, cfg.stepwise_rollouts) \
        if cfg.stepwise_rollouts > 0 else None
    result["dmcontrol_stepwise"] = stepwise
    for threads in cfg.threads:
        r = measure_episodic(thetas, seeds, cfg.duration, noise, int(threads), cfg.repeats)
        if stepwise is not None:
            r["ratio_vs_stepwise"] = r["env"]["sim_s_per_s"] / stepwise["sim_s_per_s"]
            r["ratio_vs_stepwise_rollouts"] = r["env"]["rollouts_per_s"] / stepwise["rollouts_per_s"]
        result["episodic"][str(threads)] = r
    ep = result["episodic"]
    if "1" in ep and "2" in ep:
        result["thread_speedup_2_vs_1"] = ep["1"]["env"]["seconds"] / ep["2"]["env"]["seconds"]
        result["thread_speedup_2_vs_1_full_length"] = (ep["1"]["env_full_length"]["seconds"]
                                                       / ep["2"]["env_full_length"]["seconds"])
        result["raw_thread_speedup_2_vs_1"] = ep["1"]["raw"]["seconds"] / ep["2"]["raw"]["seconds"]
    if cfg.stepwise_module:
        try:
            mod = importlib.import_module(cfg.stepwise_module)
        except ModuleNotFoundError:
            result["stepwise_env"] = None
        else:
            result["stepwise_env"] = mod.measure()
    return result


def print_table(result: dict) -> None:
    print(f"{'':24s}{'threads':>8s}{'wall s':>9s}{'rollouts/s':>12s}{'sim s/s':>10s}")
    for t, r in result["episodic"].items():
        for key, label in (("env", "(a) env"), ("env_full_length", "(a) env, no early stop"),
                           ("raw", "(b) raw mujoco.rollout")):
            x = r[key]
            print(f"{label:24s}{t:>8s}{x['seconds']:9.3f}{x['rollouts_per_s']:12.2f}{x['sim_s_per_s']:10.1f}")
        line = f"  a/b {r['ratio_vs_raw']:.3f} (rollouts/s), a_full/b {r['ratio_vs_raw_full_length']:.3f}"
        if "ratio_vs_stepwise" in r:
            line += f", a/c {r['ratio_vs_stepwise']:.1f} (sim s/s)"
        print(line)
    s = result.get("dmcontrol_stepwise")
    if s:
        print(f"{'(c) DMControlWrapper':24s}{'1':>8s}{s['seconds']:9.3f}{s['rollouts_per_s']:12.2f}{s['sim_s_per_s']:10.1f}")
    if "thread_speedup_2_vs_1" in result:
        print(f"2 threads vs 1: env {result['thread_speedup_2_vs_1']:.2f}x, env no early stop "
              f"{result['thread_speedup_2_vs_1_full_length']:.2f}x, raw {result['raw_thread_speedup_2_vs_1']:.2f}x")


@hydra.main(config_path="../configs", config_name="speed", version_base="1.3")
def main(cfg: DictConfig) -> None:
    result = run(cfg)
    out = write_json(output_path(cfg.out, "speed.json"), result)
    print_table(result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
