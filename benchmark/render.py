"""Render one rollout of a named policy or a saved vector to MP4 or GIF, headless.

    MUJOCO_GL=egl python -m benchmark.render policy=hand_tuned duration=4 out=results/render/hand_tuned.mp4
    python -m benchmark.render policy=expert_init noise=default seed=3 out=/tmp/expert.gif frame_at=0.6

Rendering needs an OpenGL back end without a screen: EGL (default, Debian libegl1 and
libgl1-mesa-dri) or OSMesa (`MUJOCO_GL=osmesa`, Debian libosmesa6), both installed by .ci/setup.
"""

from __future__ import annotations

import dataclasses

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import imageio.v2 as imageio  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from benchmark.cli import as_config_error, check_command, check_writable, hydra_command  # noqa: E402
from benchmark.common import noise_choice, output_path, resolve_theta  # noqa: E402
from benchmark.schemas import RenderConfig  # noqa: E402
from envs.config import env_configs, task_config  # noqa: E402
from envs.simulate import STATE_SPEC, Simulator  # noqa: E402


def render_rollout(theta: np.ndarray, duration: float, noise: str | dict, seed: int, fps: int, width: int,
                   height: int, camera: dict, physics: str | None = None, model: dict | None = None,
                   task: dict | None = None) -> tuple[list[np.ndarray], np.ndarray, dict]:
    """Frames (RGB uint8) at `fps` of one rollout, their times, and the rollout's metrics (the
    arguments as RenderConfig checks them)."""
    model_cfg, task_cfg = env_configs(physics, model, task)
    task_cfg = dataclasses.replace(task_cfg, noise=task_config(noise=noise).noise, time_limit=duration)
    sim = Simulator(model_cfg, task_cfg, num_threads=1)
    res = sim.rollout(theta[None], seeds=[seed], record=True, early_stop=False)  # noise-free: seed unused
    model = sim.model
    data = mujoco.MjData(model)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = camera["lookat"]
    cam.distance, cam.azimuth, cam.elevation = camera["distance"], camera["azimuth"], camera["elevation"]
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    opt.geomgroup[0] = opt.geomgroup[1] = 1  # visual geoms; collision panels (group 3) hidden
    stride = max(1, int(round(1.0 / (fps * sim.dt))))
    steps = np.arange(stride - 1, res.state.shape[1], stride)
    frames = []
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        for k in steps:
            mujoco.mj_setState(model, data, res.state[0, k], STATE_SPEC)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=cam, scene_option=opt)
            frames.append(renderer.render().copy())
    sim.close()
    metrics = {k: float(v[0]) for k, v in res.metrics().items()}
    return frames, (steps + 1) * sim.dt, metrics


def write_video(frames: list[np.ndarray], path: Path, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    elif path.suffix == ".mp4":
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8) as w:
            for f in frames:
                w.append_data(f)
    else:
        raise ValueError(f"out must end in .mp4 or .gif, got '{path.name}'")


@hydra_command("render")
def main(cfg: DictConfig) -> None:
    check_command(cfg, RenderConfig)  # every key and range, before anything is simulated
    out = check_writable(output_path(cfg.out, "rollout.mp4"), suffixes=(".mp4", ".gif"))  # before simulating
    with as_config_error():
        theta, name = resolve_theta(cfg.policy, cfg.params, cfg.physics)
    noise, _ = noise_choice(cfg)
    frames, times, metrics = render_rollout(theta, float(cfg.duration), noise, int(cfg.seed), int(cfg.fps),
                                            int(cfg.width), int(cfg.height), dict(cfg.camera), cfg.physics,
                                            OmegaConf.to_container(cfg.model), OmegaConf.to_container(cfg.task))
    write_video(frames, out, int(cfg.fps))
    print(f"{name}: juggled {metrics['duration']:.2f} s with {int(metrics['catches'])} catches; "
          f"{len(frames)} frames -> {out}")
    if cfg.frame_at is not None:
        k = int(np.argmin(np.abs(times - float(cfg.frame_at))))
        png = out.with_name(out.stem + f"_t{times[k]:.2f}s.png")
        imageio.imwrite(png, frames[k])
        print(f"frame at t = {times[k]:.2f} s -> {png}")


if __name__ == "__main__":
    main()
