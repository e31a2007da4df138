"""Speed of the episodic env against raw MuJoCo and against per-step dm_control, in one run.

    python -m benchmark.analysis.speed                     # writes results/speed.json, prints a table
    python -m benchmark.analysis.speed threads=[1] repeats=1 stepwise_rollouts=2 out=/tmp/speed.json
    python -m benchmark.analysis.speed model_noise=small threads=[1,2] stepwise_rollouts=0 out=results/speed_model_noise.json

For a batch of `population` vectors near `hand_tuned()` (noise on), `duration` s each: the env
with and without early stopping, one raw mujoco.rollout call on the same controls, raw rollouts
of the counted steps only, the dm_control task stepped through TorchRL's DMControlWrapper, the
machine's own thread scaling and (model_noise) the same batch on drawn models; every
measurement once per repeat, interleaved, the fastest kept. What each is and the ratios the
JSON reports: run_once.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import importlib
import sys
import time

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from benchmark.common import machine, noise_choice, output_path, write_json
from benchmark.cli import check_command, check_writable, hydra_command  # noqa: E402
from benchmark.analysis.schemas import SpeedConfig  # noqa: E402  (registers this command's schema)
from envs.config import ModelConfig, env_configs, physics_version, resolve_task_config, task_config
from envs.episodic import JugglingEpisodicEnv
from envs.juggling import load
from envs.policies import hand_tuned
from envs.policy import LOWER, UPPER, control_sequence
from envs.simulate import Simulator


def batch(population: int, perturbation: float, seed: int, physics: str | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = hand_tuned(physics).numpy()[None] + perturbation * rng.standard_normal((population, len(LOWER)))
    return np.clip(x, LOWER, UPPER)


def timed(fn) -> tuple[float, object]:
    """(wall seconds, result) of one call."""
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


class EpisodicCase:
    """(a), (a_full), (b) and (b_counted) at one thread count; `measure()` times each once."""

    KEYS = ("env", "env_full_length", "raw", "raw_counted")

    def __init__(self, thetas, seeds, duration, noise, threads, model_cfg=None, task_cfg=None, model_noise=None):
        n = self.n = len(thetas)
        self.threads, self.duration = threads, duration
        self.env = env = JugglingEpisodicEnv(population=n, noise=noise, time_limit=duration, num_threads=threads,
                                             model_cfg=model_cfg, task_cfg=task_cfg)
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
        ctrl = np.stack([control_sequence(th, n_steps, sim.dt, sim.policy_cfg, warn=False, substeps=sim.substeps)[0]
                         for th in thetas])
        model = sim.model
        datas = [mujoco.MjData(model) for _ in range(threads)]
        self._runner = runner = mj_rollout.Rollout(nthread=threads) if threads > 1 else None

        def run_raw():
            if runner is None:
                return mj_rollout.rollout(model, datas[0], states, ctrl)
            return runner.rollout([model] * n, datas, states, ctrl)

        out = run_env()  # warm-up (caches the ball's rest offset, allocates)
        self.durations = out["next", "reward"].squeeze(-1).numpy()
        # b_counted: each rollout's counted steps (those up to and including the failing one)
        counted = np.minimum(np.round(self.durations / sim.dt).astype(int) + 1, n_steps)
        order = np.argsort(-counted, kind="stable")
        self._singles = singles = [mj_rollout.Rollout(nthread=0) for _ in range(threads)]
        self._pool = pool = concurrent.futures.ThreadPoolExecutor(max_workers=threads)

        def run_counted_on(w: int):
            for i in order[w::threads]:  # longest first, dealt round the threads
                singles[w].rollout(model, datas[w], states[i:i + 1], ctrl[i:i + 1, :counted[i]])

        def run_counted():
            list(pool.map(run_counted_on, range(threads)))

        self.fns = dict(zip(self.KEYS, (run_env, run_full, run_raw, run_counted)))
        self.env_mn = None
        if model_noise is not None:  # the same batch on drawn models (envs.model_noise)
            self.env_mn = env_mn = JugglingEpisodicEnv(population=n, noise=noise, time_limit=duration,
                                                       num_threads=threads, model_cfg=model_cfg, task_cfg=task_cfg,
                                                       model_noise=model_noise)

            def run_env_mn():
                env_mn.set_seed(int(seeds[0]))
                return env_mn.step(action.clone())

            def run_full_mn():
                return env_mn.sim.rollout(thetas, seeds=list(seeds), early_stop=False)

            model_pool = env_mn.sim._model_pool

            def build_models():  # what a batch adds: one draw and one model update per rollout
                for i, sd in enumerate(seeds):
                    model_pool.apply(i, env_mn.sim.draw_model(int(sd)))

            self._build_models = build_models
            self.build_times = []
            out_mn = run_env_mn()  # warm-up (builds the per-rollout model copies)
            self.durations_mn = out_mn["next", "reward"].squeeze(-1).numpy()
            # interleaved with the nominal kinds: nominal a, drawn a, nominal a_full, drawn a_full, ...
            fns = {}
            for k, fn in self.fns.items():
                fns[k] = fn
                if k == "env":
                    fns["env_model_noise"] = run_env_mn
                if k == "env_full_length":
                    fns["env_full_length_model_noise"] = run_full_mn
            self.fns = fns
        self.times = {k: [] for k in self.fns}

    def measure(self) -> None:
        for k, fn in self.fns.items():
            self.times[k].append(timed(fn)[0])
        if self.env_mn is not None:
            self.build_times.append(timed(self._build_models)[0])

    def close(self) -> None:
        if self._runner is not None:
            self._runner.close()
        for r in self._singles:
            r.close()
        self._pool.shutdown()
        self.env.close()
        if self.env_mn is not None:
            self.env_mn.close()

    def result(self) -> dict:
        n, t = self.n, {k: min(v) for k, v in self.times.items()}
        sim_env = float(self.durations.sum())
        sim = {"env": sim_env, "env_full_length": n * self.duration, "raw": n * self.duration, "raw_counted": sim_env}
        out = {"threads": self.threads, "rollouts": n, "mean_duration": float(self.durations.mean())}
        for k in self.KEYS:
            out[k] = {"seconds": t[k], "rollouts_per_s": n / t[k], "sim_s_per_s": sim[k] / t[k],
                      "all_seconds": self.times[k]}
        out.update(ratio_vs_raw=t["raw"] / t["env"], ratio_vs_raw_counted=t["raw_counted"] / t["env"],
                   ratio_vs_raw_full_length=t["raw"] / t["env_full_length"], durations=self.durations.tolist())
        if self.env_mn is not None:
            sim_mn = float(self.durations_mn.sum())
            out["model_noise"] = {
                "env": {"seconds": t["env_model_noise"], "rollouts_per_s": n / t["env_model_noise"],
                        "sim_s_per_s": sim_mn / t["env_model_noise"], "all_seconds": self.times["env_model_noise"]},
                "env_full_length": {"seconds": t["env_full_length_model_noise"],
                                    "rollouts_per_s": n / t["env_full_length_model_noise"],
                                    "sim_s_per_s": n * self.duration / t["env_full_length_model_noise"],
                                    "all_seconds": self.times["env_full_length_model_noise"]},
                "full_length_ratio": t["env_full_length_model_noise"] / t["env_full_length"],
                "wall_ratio": t["env_model_noise"] / t["env"],
                "per_sim_second_ratio": (t["env_model_noise"] / sim_mn) / (t["env"] / sim_env),
                # per repeat (the same moment of the machine's load): drawn / nominal
                "full_length_ratio_per_repeat": [a / b for a, b in zip(self.times["env_full_length_model_noise"],
                                                                       self.times["env_full_length"])],
                "wall_ratio_per_repeat": [a / b for a, b in zip(self.times["env_model_noise"], self.times["env"])],
                "mean_duration": float(self.durations_mn.mean()), "durations": self.durations_mn.tolist(),
                # the per-batch work model noise adds (draws, array updates, mj_setConst), timed alone
                "model_build_seconds": min(self.build_times), "model_build_us_per_rollout": 1e6 * min(self.build_times) / n,
                "model_build_fraction_of_nominal_batch": min(self.build_times) / t["env"],
            }
        return out


def juggling_scaling(repeats: int, model_cfg=None, n: int = 24, seconds: float = 5.0, task_cfg=None,
                     physics: str | None = None) -> dict:
    """The machine's own thread scaling of juggling steps: raw mujoco.rollout of `n` identical
    noise-free hand_tuned() rollouts (juggling all along, so every step has funnel contacts),
    perfectly balanced, on 1 and on 2 threads. No env can scale better than this."""
    task = resolve_task_config(task_cfg or task_config(), "none", seconds)
    sim = Simulator(model_cfg, task, num_threads=1)
    steps = int(round(seconds / sim.dt))
    states = np.tile(sim.initial_state(None), (n, 1))
    ctrl = np.tile(control_sequence(hand_tuned(physics).numpy(), steps, sim.dt, warn=False,
                                    substeps=sim.substeps)[0][None], (n, 1, 1))
    datas = [mujoco.MjData(sim.model) for _ in range(2)]
    times = {"1": [], "2": []}
    with mj_rollout.Rollout(nthread=2) as two:
        for _ in range(repeats):
            times["1"].append(timed(lambda: mj_rollout.rollout(sim.model, datas[0], states, ctrl))[0])
            times["2"].append(timed(lambda: two.rollout([sim.model] * n, datas, states, ctrl))[0])
    sim.close()
    t1, t2 = min(times["1"]), min(times["2"])
    return {"rollouts": n, "seconds_each": seconds, "us_per_step_1_thread": 1e6 * t1 / (n * steps),
            "speedup_2_vs_1": t1 / t2, "all_seconds": times}


def _stepwise_pass(thetas, seeds, duration, noise, rollouts, model_cfg=None, task_cfg=None) -> dict:
    """(c): each rollout stepped one control step at a time through TorchRL's DMControlWrapper."""
    from torchrl.envs.libs.dm_control import DMControlWrapper
    from torchrl.envs.utils import step_mdp

    dm = load(model_cfg, resolve_task_config(task_cfg or task_config(), noise, duration))
    env = DMControlWrapper(dm)
    dt = float(dm.physics.model.opt.timestep)
    n_steps = int(round(duration / dt))
    substeps = (model_cfg or ModelConfig()).physics.substeps
    total_sim, durations = 0.0, []
    t0 = time.perf_counter()
    for th, seed in zip(thetas[:rollouts], seeds[:rollouts]):
        ctrl, _ = control_sequence(th, n_steps, dt, warn=False, substeps=substeps)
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


def configs(cfg: DictConfig) -> tuple[ModelConfig, "TaskConfig", str]:
    """The model and task of `physics` with the model.* / task.* fields and `warmstart` on top
    (SpeedConfig has checked them)."""
    model_cfg, task_cfg = env_configs(cfg.physics, OmegaConf.to_container(cfg.model), OmegaConf.to_container(cfg.task))
    model_cfg = dataclasses.replace(model_cfg, physics=dataclasses.replace(model_cfg.physics, warmstart=cfg.warmstart))
    return model_cfg, task_cfg, physics_version(model_cfg, task_cfg, base=cfg.physics)


def model_noise_choice(cfg: DictConfig, model_cfg):
    """The model_noise option as an envs.model_noise.ModelNoiseConfig, or None for none (SpeedConfig
    has checked it against the model)."""
    from envs.model_noise import resolve_model_noise

    mn = resolve_model_noise(OmegaConf.to_container(cfg.model_noise, resolve=True))
    return None if mn.is_none else mn


def run_once(cfg: DictConfig) -> dict:
    """One whole measurement:

    For a batch of `population` vectors near `hand_tuned()` (noise on), `duration` s each:
      (a) env        JugglingEpisodicEnv.step: one rollout per vector, early stop at a drop.
      (a_full)       the same simulator with early stopping off: every rollout runs `duration` s, so
                     a_full / raw is the env's pure overhead (controls, chunking, metrics).
      (b) raw        one mujoco.rollout call on the same model, initial states and control sequences,
                     the same threads: the limit on this machine (always the full `duration`).
      (b_counted)    raw mujoco.rollout of exactly the steps that count (each rollout up to its drop,
                     known from (a)), one call per rollout, longest first over the threads: what no
                     early-stopping env can beat. raw_counted / (c) bounds a/c on this machine.
      (c) stepwise   the dm_control task stepped one control step at a time through TorchRL's
                     DMControlWrapper (what a user would otherwise write), for `stepwise_rollouts` of
                     the batch's set-ups, stopping at the drop like (a).
      (scaling)      raw mujoco.rollout of 24 identical noise-free hand_tuned() rollouts (juggling all
                     along), perfectly balanced, on 1 and 2 threads: this machine's own scaling of
                     juggling steps, the ceiling of every env's thread speedup.
    Every measurement is taken once per repeat, interleaved across kinds and thread counts (the
    machine is shared), and the fastest is kept; `all_seconds` lists every time.
    Figures: rollouts per second and simulated seconds per wall second. `ratio_vs_raw` is a/b in
    rollouts per second (what a learner waits for); `ratio_vs_raw_full_length` is a_full/b in
    simulated seconds per second; `ratio_vs_stepwise` is a/c in simulated seconds per second;
    `ratio_vs_raw_counted` is a/b_counted (the cost of early stopping and of the env's Python work)
    and `stepwise_bound` is b_counted/c.
      (model noise)  with model_noise=<preset> (envs.model_noise): the same batch on models drawn
                     per rollout, timed in the same interleaved repeats as (a) and (a_full) on the
                     nominal model: `model_noise.full_length_ratio` = a_full(drawn) / a_full(nominal)
                     wall seconds (the same simulated seconds: the cost of drawing and running one
                     model per rollout), `wall_ratio` = a(drawn) / a(nominal) (early stop: the drawn
                     models drop at other times, so this also counts the changed durations) and
                     `per_sim_second_ratio` (a's wall seconds per simulated second, drawn / nominal).
    """
    noise, noise_name = noise_choice(cfg)
    model_cfg, task_cfg, version = configs(cfg)
    model_noise = model_noise_choice(cfg, model_cfg)
    thetas = batch(cfg.population, cfg.perturbation, cfg.seed, cfg.physics)
    seeds = np.arange(cfg.seed, cfg.seed + cfg.population)
    result = {"command": " ".join(["python -m benchmark.analysis.speed", *sys.argv[1:]]),
              "config": OmegaConf.to_container(cfg, resolve=True),
              "machine": machine(), "noise": noise_name, "physics": version, "episodic": {}}
    if model_noise is not None:
        result["model_noise"] = model_noise.as_dict()
    cases = {int(t): EpisodicCase(thetas, seeds, cfg.duration, noise, int(t), model_cfg, task_cfg, model_noise)
             for t in cfg.threads}
    passes = []
    # every measurement once per repeat, interleaved across thread counts and kinds, so that a
    # busy neighbour slows all of them alike; the fastest of each is kept
    for rep in range(cfg.repeats):
        for case in cases.values():
            case.measure()
        if cfg.stepwise_rollouts > 0 and rep < cfg.stepwise_repeats:
            passes.append(_stepwise_pass(thetas, seeds, cfg.duration, noise, cfg.stepwise_rollouts, model_cfg,
                                         task_cfg))
    if 1 in cases and 2 in cases:
        result["raw_juggling_scaling"] = juggling_scaling(cfg.repeats, model_cfg, task_cfg=task_cfg,
                                                          physics=cfg.physics)
    stepwise = None
    if passes:
        stepwise = {**min(passes, key=lambda p: p["seconds"]), "all_seconds": [p["seconds"] for p in passes]}
    result["dmcontrol_stepwise"] = stepwise
    for threads, case in cases.items():
        r = case.result()
        case.close()
        if stepwise is not None:
            r["ratio_vs_stepwise"] = r["env"]["sim_s_per_s"] / stepwise["sim_s_per_s"]
            r["ratio_vs_stepwise_rollouts"] = r["env"]["rollouts_per_s"] / stepwise["rollouts_per_s"]
            r["stepwise_bound"] = r["raw_counted"]["sim_s_per_s"] / stepwise["sim_s_per_s"]
        result["episodic"][str(threads)] = r
    ep = result["episodic"]
    if "1" in ep and "2" in ep:
        result["thread_speedup_2_vs_1"] = ep["1"]["env"]["seconds"] / ep["2"]["env"]["seconds"]
        result["thread_speedup_2_vs_1_full_length"] = (ep["1"]["env_full_length"]["seconds"]
                                                       / ep["2"]["env_full_length"]["seconds"])
        result["raw_thread_speedup_2_vs_1"] = ep["1"]["raw"]["seconds"] / ep["2"]["raw"]["seconds"]
        result["raw_counted_thread_speedup_2_vs_1"] = (ep["1"]["raw_counted"]["seconds"]
                                                       / ep["2"]["raw_counted"]["seconds"])
        result["raw_juggling_thread_speedup_2_vs_1"] = result["raw_juggling_scaling"]["speedup_2_vs_1"]
    return result


RATIOS = ("ratio_vs_raw", "ratio_vs_raw_full_length", "ratio_vs_raw_counted", "ratio_vs_stepwise", "stepwise_bound")
MODEL_NOISE_RATIOS = ("full_length_ratio", "wall_ratio", "per_sim_second_ratio")
SPEEDUPS = ("thread_speedup_2_vs_1", "thread_speedup_2_vs_1_full_length", "raw_thread_speedup_2_vs_1",
            "raw_counted_thread_speedup_2_vs_1", "raw_juggling_thread_speedup_2_vs_1")


def run(cfg: DictConfig) -> dict:
    """`runs` whole measurements one after the other (the host's load drifts between them): the
    last one in full, and every run's ratios with their min / median / max."""
    runs = [run_once(cfg) for _ in range(cfg.runs)]
    result = runs[-1]
    per_run = []
    for r in runs:
        row = {k: r[k] for k in SPEEDUPS if k in r}
        for t, e in r["episodic"].items():
            row.update({f"{t}/{k}": e[k] for k in RATIOS if k in e})
            if "model_noise" in e:
                row.update({f"{t}/model_noise_{k}": e["model_noise"][k] for k in MODEL_NOISE_RATIOS})
        row["dmcontrol_sim_s_per_s"] = r["dmcontrol_stepwise"]["sim_s_per_s"] if r["dmcontrol_stepwise"] else None
        per_run.append(row)
    result["runs"] = per_run
    import os

    result["load_average_at_end"] = list(os.getloadavg())  # machine() has the one at the start
    result["runs_summary"] = {k: {"min": min(x[k] for x in per_run), "median": float(np.median([x[k] for x in per_run])),
                                  "max": max(x[k] for x in per_run)}
                              for k in per_run[0] if per_run[0][k] is not None}
    if cfg.stepwise_module:
        try:
            mod = importlib.import_module(cfg.stepwise_module)
        except ModuleNotFoundError:
            result["stepwise_env"] = None
        else:
            result["stepwise_env"] = mod.measure()
    return result


def print_table(result: dict) -> None:
    print(f"{'':26s}{'threads':>8s}{'wall s':>9s}{'rollouts/s':>12s}{'sim s/s':>10s}")
    for t, r in result["episodic"].items():
        for key, label in (("env", "(a) env"), ("env_full_length", "(a) env, no early stop"),
                           ("raw", "(b) raw mujoco.rollout"), ("raw_counted", "(b) raw, counted steps")):
            x = r[key]
            print(f"{label:26s}{t:>8s}{x['seconds']:9.3f}{x['rollouts_per_s']:12.2f}{x['sim_s_per_s']:10.1f}")
        line = (f"  a/b {r['ratio_vs_raw']:.3f} (rollouts/s), a_full/b {r['ratio_vs_raw_full_length']:.3f}, "
                f"a/b_counted {r['ratio_vs_raw_counted']:.3f}")
        if "ratio_vs_stepwise" in r:
            line += f", a/c {r['ratio_vs_stepwise']:.1f} (sim s/s; b_counted/c {r['stepwise_bound']:.1f})"
        print(line)
    for t, r in result["episodic"].items():
        m = r.get("model_noise")
        if m:
            print(f"model noise, {t} thread(s): no early stop {m['full_length_ratio']:.3f} x nominal wall time "
                  f"(per repeat {min(m['full_length_ratio_per_repeat']):.3f}-{max(m['full_length_ratio_per_repeat']):.3f}); "
                  f"early stop {m['wall_ratio']:.3f} x, per simulated second {m['per_sim_second_ratio']:.3f} x; "
                  f"building the models {m['model_build_us_per_rollout']:.0f} us per rollout "
                  f"({100 * m['model_build_fraction_of_nominal_batch']:.3f} % of the nominal batch)")
    s = result.get("dmcontrol_stepwise")
    if s:
        print(f"{'(c) DMControlWrapper':26s}{'1':>8s}{s['seconds']:9.3f}{s['rollouts_per_s']:12.2f}{s['sim_s_per_s']:10.1f}")
    if "thread_speedup_2_vs_1" in result:
        print(f"2 threads vs 1: env {result['thread_speedup_2_vs_1']:.2f}x, env no early stop "
              f"{result['thread_speedup_2_vs_1_full_length']:.2f}x, raw {result['raw_thread_speedup_2_vs_1']:.2f}x, "
              f"raw counted steps {result['raw_counted_thread_speedup_2_vs_1']:.2f}x, raw balanced juggling "
              f"{result['raw_juggling_thread_speedup_2_vs_1']:.2f}x")
    if len(result.get("runs", [])) > 1:
        print(f"over {len(result['runs'])} runs (min / median / max):")
        for k, v in result["runs_summary"].items():
            print(f"  {k:40s}{v['min']:8.2f}{v['median']:8.2f}{v['max']:8.2f}")


@hydra_command("speed")
def main(cfg: DictConfig) -> None:
    check_command(cfg, SpeedConfig)
    check_writable(output_path(cfg.out, "speed.json"))  # before any measurement
    result = run(cfg)
    out = write_json(output_path(cfg.out, "speed.json"), result)
    print_table(result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
