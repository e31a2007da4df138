"""How a batch is simulated: chunks, threads and the solver's warm start change nothing; errors surface."""

import mujoco
import numpy as np
import pytest

from envs import simulate
from envs.config import ModelConfig, PhysicsConfig, task_config
from envs.policies import expert_init, hand_tuned
from envs.policy import control_sequence
from envs.simulate import Simulator

WARM = ModelConfig(physics=PhysicsConfig(warmstart=True))


def _thetas(n, seed=0):
    rng = np.random.default_rng(seed)
    return hand_tuned().numpy()[None] + 0.003 * rng.standard_normal((n, 21))


def test_warm_start_is_carried_from_chunk_to_chunk():
    """With the warm start on, 0.02-s chunks on 2 threads give the trajectory of plain mj_step."""
    task = task_config(noise="default", time_limit=1.5)
    th = _thetas(3)
    chunked = Simulator(WARM, task, num_threads=2, chunk_seconds=0.02).rollout(
        th, seeds=[1, 2, 3], record=True, early_stop=False)
    sim = Simulator(WARM, task, num_threads=1)
    model, data = sim.model, mujoco.MjData(sim.model)
    for i, seed in enumerate([1, 2, 3]):
        mujoco.mj_setState(model, data, sim.initial_state(seed), simulate.STATE_SPEC)
        data.qacc_warmstart[:] = 0.0
        n = chunked.state.shape[1]  # 1.5 s of physics steps
        ctrl, _ = control_sequence(th[i], n, sim.dt, warn=False, substeps=sim.substeps)
        out = np.empty(sim.nstate)
        for k in range(n):
            data.ctrl[:] = ctrl[k]
            mujoco.mj_step(model, data)
            mujoco.mj_getState(model, data, out, simulate.STATE_SPEC)
            assert np.array_equal(out, chunked.state[i, k]), (i, k)
    # and the warm start matters: without it the same rollouts differ
    cold = Simulator(task_cfg=task, num_threads=1).rollout(th, seeds=[1, 2, 3], record=True, early_stop=False)
    assert not np.array_equal(cold.state, chunked.state)


@pytest.mark.parametrize("chunk", [0.01, 0.37, 20.0])
def test_chunk_size_and_threads_do_not_change_results(chunk):
    task = task_config(noise="default", time_limit=4.0)
    th = _thetas(5, seed=2)
    ref = Simulator(task_cfg=task, num_threads=1, chunk_seconds=0.2).rollout(th, seeds=list(range(5)))
    other = Simulator(task_cfg=task, num_threads=2, chunk_seconds=chunk).rollout(th, seeds=list(range(5)))
    for k in simulate.METRIC_KEYS + ("steps",):
        np.testing.assert_array_equal(getattr(ref, k), getattr(other, k), err_msg=k)
    assert len(set(ref.duration.tolist())) > 1


def test_a_failing_chunk_reaches_the_caller_and_the_simulator_recovers(monkeypatch):
    sim = Simulator(task_cfg=task_config(noise="default", time_limit=2.0), num_threads=2, chunk_seconds=0.1)
    th = np.tile(expert_init().numpy(), (4, 1))
    good = sim.rollout(th, seeds=[0, 1, 2, 3])
    original = simulate._Batch._chunk

    def broken(self, runner, data, i):
        if i == 2 and self.cursors[i].start >= 200:
            raise RuntimeError("injected fault in rollout 2")
        return original(self, runner, data, i)

    monkeypatch.setattr(simulate._Batch, "_chunk", broken)
    with pytest.raises(RuntimeError, match="injected fault in rollout 2"):
        sim.rollout(th, seeds=[0, 1, 2, 3])
    monkeypatch.setattr(simulate._Batch, "_chunk", original)
    again = sim.rollout(th, seeds=[0, 1, 2, 3])
    np.testing.assert_array_equal(good.duration, again.duration)
    np.testing.assert_array_equal(good.peak_acc_g, again.peak_acc_g)


def test_more_threads_than_rollouts_and_a_single_step():
    sim = Simulator(task_cfg=task_config(noise="none", time_limit=1.0), num_threads=2)
    r = sim.rollout(hand_tuned().numpy()[None], duration=sim.dt)
    assert r.steps.tolist() == [1] and r.simulated_steps.tolist() == [1] and r.duration[0] == pytest.approx(sim.dt)


def test_an_error_in_the_callers_thread_stops_the_workers(monkeypatch):
    sim = Simulator(task_cfg=task_config(noise="default", time_limit=3.0), num_threads=2, chunk_seconds=0.05)
    th = _thetas(4)
    good = sim.rollout(th, seeds=[0, 1, 2, 3])

    def broken(self, rows, sd, valid):
        raise ValueError("injected fault in the metrics")

    monkeypatch.setattr(simulate.MetricAccumulator, "update", broken)
    with pytest.raises(ValueError, match="injected fault in the metrics"):
        sim.rollout(th, seeds=[0, 1, 2, 3])
    monkeypatch.undo()
    again = sim.rollout(th, seeds=[0, 1, 2, 3])  # the pool's threads are free again
    np.testing.assert_array_equal(good.duration, again.duration)


def test_a_simulator_collected_while_threads_start_does_not_block(monkeypatch):
    """__del__ must not join its threads: the collector may run it inside Thread.start()."""
    import concurrent.futures

    joined = []
    real = concurrent.futures.ThreadPoolExecutor.shutdown

    def spy(self, wait=True, **kw):
        joined.append(wait)
        return real(self, wait=False, **kw)

    monkeypatch.setattr(concurrent.futures.ThreadPoolExecutor, "shutdown", spy)
    sim = Simulator(task_cfg=task_config(noise="none", time_limit=0.2), num_threads=2)
    sim.rollout(hand_tuned().numpy()[None])
    sim.__del__()
    assert joined == [False]
    sim.close()  # closed already: nothing more
    assert joined == [False]
