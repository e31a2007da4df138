"""The episodic learners' Trainer: ask/tell learners (algos.REGISTRY) on an episodic env.

One update: the learner asks `rollouts_per_update` vectors theta; they run as one batch (one
step of the env's `_target_`, e.g. envs.JugglingEpisodicEnv or the real WAM's
envs.hardware.WamEpisodicEnv); the learner is told the durations. The trainer sets the env's
seed to benchmark.seeds.rollout_seed(seed, update, 0) before the step (TorchRL's set_seed), and
the env gives rollout i seed + i and reports it. Evaluations run the learner's mean.

Samples outside the env's parameter box (its action spec) are handled by `out_of_bounds`:
"clip" (default) executes the projection onto the box, logs the executed theta with clipped=true
and tells the learner the sample it asked for with the return of its projection (pycma requires
its own samples back; for eREPS this keeps the update a fit to its own search distribution);
"error" passes the sample on, and the env stops the run with its message naming the batch
index and the parameter. theta is validated by the env alone.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import hydra
import numpy as np
import torch

import algos
from benchmark.contract import RunSpec, TrainConfigError, Trainer, UpdateResult
from benchmark.seeds import eval_seed, rollout_seed



def model_records(out, n: int) -> list[dict[str, Any]] | None:
    """Each rollout's drawn model from an episodic step's output (its ("model", name) keys, present
    with env.model_noise only), as JSON-ready dicts for rollouts.jsonl; None without them."""
    if "model" not in out.keys():
        return None
    model = out["model"]
    cols = {k: model[k].reshape(n, -1).tolist() for k in model.keys()}
    return [{k: (v[i] if len(v[i]) > 1 else v[i][0]) for k, v in cols.items()} for i in range(n)]


def initial_distribution(init: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """x0 = the named initial policy, sigma0 = per-parameter std (rad for angles, s for times)."""
    from envs.policies import named
    from envs.policy import N_PARAMS, TIME_IDX

    x0 = named(init["policy"])
    if init.get("std") is not None:
        sigma0 = torch.tensor(init["std"], dtype=torch.float64)
    else:
        sigma0 = torch.full((N_PARAMS,), init["std_rad"], dtype=torch.float64)
        sigma0[list(TIME_IDX)] = init["std_s"]
    return x0, sigma0


def one_blas_thread() -> None:
    """Limit numpy's and scipy's BLAS (OpenBLAS, MKL) to one thread for the rest of the process
    (threadpoolctl); MuJoCo's C threads are not BLAS and keep theirs."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


class EpisodicTrainer(Trainer):
    """ask -> one batch of whole rollouts -> tell, for every learner in algos.REGISTRY.

    Contextual learners (those with `ask_contexts`, e.g. algos.creps) on an env that reports
    contexts (envs.contextual.JugglingContextualEpisodicEnv, `env=contextual`): the env's reset
    reports the measured releases of the next step's rollouts, each standardised by the env's
    nominal release and spread, phi = (context - env.context_nominal) / env.context_scale; the
    learner asks one theta per phi and is told (phi, theta, duration); rollouts.jsonl adds each
    rollout's context; evaluations run the mean policy mu + K phi at each evaluation rollout's own
    context. The summary's learner_metrics hold what rebuilds that policy for any rollout (K, the
    nominal release and spread, the env's context noise and out_of_bounds: benchmark.common.
    ContextualPolicy). Any other pairing runs the plain path: an ordinary learner ignores the
    contexts (the rollouts are the plain task's), and a contextual learner on the plain env sees
    phi = 0.
    """

    # the thesis protocol ([thesis] 6.1/6.2) for the keys a run leaves null
    defaults: ClassVar[dict[str, Any]] = {"rollouts_per_update": 25, "init.policy": "expert_init",
                                          "init.std_rad": 0.005, "init.std_s": 0.005,
                                          "out_of_bounds": "clip"}

    def __init__(self, run: RunSpec):
        self.run = run
        self.init = dict(run.init)
        # one torch thread: the learners' algebra is 21-D, where intra-op threads cost more than
        # they save (a 21 x 21 Cholesky takes microseconds on one thread and milliseconds when two
        # contend with MuJoCo's C threads, which do the parallel work). The results are the same
        # bits (tests/test_contract.py's fixtures).
        torch.set_num_threads(1)
        # and one BLAS thread for numpy/scipy: scipy's L-BFGS-B (the eREPS dual, 1-D) would wake
        # OpenBLAS's threads at every iteration. Same bits.
        one_blas_thread()
        x0, sigma0 = initial_distribution(self.init)
        self.learner = algos.make(run.algo, x0, sigma0, **run.algo_config)
        n = run.rollouts_per_update
        if self.learner.popsize != n:
            raise TrainConfigError(f"learner {run.algo!r} asks {self.learner.popsize} samples per update, but "
                             f"rollouts_per_update is {n}: give its config a popsize field")
        # plain dicts, not DictConfig; the env's seed is set before every batch (learn)
        self.env = hydra.utils.instantiate(run.env, population=n, noise=run.noise, _convert_="all")
        task_cfg = getattr(self.env, "task_cfg", None)
        self.time_limit = float(task_cfg.time_limit if task_cfg is not None else run.env["time_limit"])
        self.num_threads = getattr(self.env, "num_threads", None)
        self.box = self.env.action_spec_unbatched  # the parameter box the env enforces
        self.clipped_samples = 0
        self.contextual = hasattr(self.learner, "ask_contexts") and hasattr(self.env, "contexts")
        if self.contextual:  # the learner takes the env's contexts (e.g. creps's context_columns) before any rollout
            self.learner.policy(self._phi(np.asarray(self.env.context_nominal)[None]))

    def _phi(self, ctx: np.ndarray) -> torch.Tensor:
        """The standardised contexts phi [n, c] of measured contexts [n, c]."""
        return torch.as_tensor((ctx - self.env.context_nominal) / self.env.context_scale, dtype=torch.float64)

    def _project(self, theta: torch.Tensor) -> torch.Tensor:
        """theta ([21] or [n, 21]) projected onto the env's box with out_of_bounds=clip, else as it is."""
        if self.run.out_of_bounds == "clip":
            return self.box.project(theta)
        return theta

    def learn(self, update: int, log) -> UpdateResult:
        from tensordict import TensorDict

        n = self.run.rollouts_per_update
        self.env.set_seed(rollout_seed(self.run.seed, update, 0))
        if self.contextual:  # the contexts of the rollouts the next step runs
            contexts = self.env.reset()["context"].numpy()
            phi = self._phi(contexts)
            asked = self.learner.ask_contexts(phi)
        else:
            asked = self.learner.ask()
        executed = self._project(asked)
        clipped = (executed != asked).any(dim=1)
        out = self.env.step(TensorDict({"action": executed.clone()}, batch_size=[n]))["next"]
        durations = out["duration"].reshape(n).to(torch.float64)
        catches = out["catches"].reshape(n)
        seeds = out["seed"].reshape(n)
        models = model_records(out, n)
        wall = time.time()
        log.rollouts([{"update": update, "index": i, "theta": executed[i].tolist(),
                       "duration": float(durations[i]), "catches": int(catches[i]),
                       "seed": int(seeds[i]), "clipped": bool(clipped[i]),
                       **({} if models is None else {"model": models[i]}),
                       **({"context": contexts[i].tolist()} if self.contextual else {}),
                       "wall_time": round(wall, 3)} for i in range(n)])
        if self.contextual:
            self.learner.tell_contexts(phi, asked, durations)
        else:
            self.learner.tell(asked, durations)
        self.clipped_samples += int(clipped.sum())
        d = durations.numpy()
        at_cap = self.time_limit - 1e-9
        scalars = {"charts/mean_duration": float(d.mean()), "charts/median_duration": float(np.median(d)),
                   "charts/max_duration": float(d.max()), "charts/fraction_at_limit": float((d >= at_cap).mean()),
                   "charts/clipped_fraction": float(clipped.double().mean()),
                   **{f"learner/{k}": v for k, v in self.learner.diagnostics().items()}}
        return UpdateResult(rollouts=n, experience_seconds=float(durations.sum()), scalars=scalars,
                            progress={"learn_mean_s": f"{d.mean():.2f}",  # this update's learning rollouts
                                      "learn_at_limit": f"{(d >= at_cap).mean():.0%}"})

    def evaluate(self, update: int) -> np.ndarray:
        # the mean policy's evaluations run on the nominal model, also when the learning rollouts
        # draw their models (env.model_noise): they measure the policy on the model it is for
        nominal = {"nominal_model": True} if getattr(self.env, "randomised", False) else {}
        theta = self.learner.mean
        if self.contextual:  # the mean policy at each evaluation rollout's own context
            first = eval_seed(self.run.seed, update)
            theta = self.learner.policy(self._phi(self.env.contexts(range(first, first + self.run.eval_rollouts),
                                                                    **nominal)))
        res = self.env.evaluate(self._project(theta), self.run.eval_rollouts,
                                seed=eval_seed(self.run.seed, update), **nominal)
        return np.asarray(res["duration"], dtype=np.float64).reshape(-1)

    def robustness(self, rc) -> dict[str, Any]:
        """The final mean policy on the nominal model and on envs.model_shift's shifted models
        (train's `robustness`, a benchmark.train.RobustnessEvalConfig), with the env's set-up
        noise and no model noise; seeds benchmark.seeds.robustness_seed."""
        import dataclasses

        from benchmark.seeds import robustness_seed
        from envs.model_shift import shifted_evaluation

        sim = getattr(self.env, "sim", None)
        if sim is None:
            raise TrainConfigError("robustness needs the simulated env (env=sim): the shifted models are simulations")
        task_cfg = sim.task_cfg
        duration = float(rc.duration if rc.duration is not None else task_cfg.time_limit)
        task_cfg = dataclasses.replace(task_cfg, time_limit=duration)
        theta = self._project(self.learner.mean).detach().cpu().numpy()
        seeds = [robustness_seed(self.run.seed, j) for j in range(rc.rollouts)]
        ev = shifted_evaluation(theta, sim.model_cfg, task_cfg, rc.parameters, rc.shifts, seeds,
                                num_threads=sim.num_threads)
        return {"what": "the final mean policy on the nominal model and on one-parameter shifted models "
                        "(benchmark.train robustness; envs.model_shift.shifted)",
                "algo": self.run.algo, "seed": self.run.seed, "theta": theta.tolist(),
                "physics": getattr(self.env, "physics", None), "trained_model_noise": sim.model_noise.as_dict(),
                "noise": self.run.noise, "rollouts": rc.rollouts, "duration": duration, "seeds": seeds,
                "parameters": list(rc.parameters), **ev}

    def state_dict(self) -> dict[str, Any]:
        return {"learner": self.learner.state_dict(), "clipped_samples": self.clipped_samples}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.learner.load_state_dict(state["learner"])
        self.clipped_samples = int(state["clipped_samples"])

    def summary_fields(self) -> dict[str, Any]:
        fields = {"init_policy": self.init["policy"], "init": self.init, "clipped_samples": self.clipped_samples,
                  "final_mean": self.learner.mean.tolist(), "physics": getattr(self.env, "physics", None)}
        if self.contextual:  # the final policy is mu + K (context - nominal) / scale, projected as in _project
            import dataclasses

            fields["learner_metrics"] = {"context_gain": self.learner.gain.tolist(),
                                         "context_nominal": self.env.context_nominal.tolist(),
                                         "context_scale": self.env.context_scale.tolist(),
                                         "context_noise": dataclasses.asdict(self.env.context_noise),
                                         "out_of_bounds": self.run.out_of_bounds}
        return fields

    def close(self) -> None:
        self.env.close()
