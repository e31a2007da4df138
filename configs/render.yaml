# python -m benchmark.render policy=hand_tuned duration=4 out=results/render/hand_tuned.mp4
defaults:
  - render_schema   # benchmark.schemas.RenderConfig (Hydra ConfigStore)
  - noise: none   # the set-up noise group: none | default (configs/noise/)
  - _self_
policy: hand_tuned      # hand_tuned | expert_init (ignored when params is set)
params: null            # or a saved vector (.json, .npy, .pt)
duration: 4.0           # s simulated (the rollout continues after a drop, to show it)
seed: 0                 # the set-up seed when noise=default
fps: 30                 # video frames per simulated second (real-time playback)
width: 640
height: 480
camera: {lookat: [0.45, 0.0, 1.05], distance: 2.4, azimuth: 120.0, elevation: -8.0}
out: null               # .mp4 or .gif (null: rollout.mp4 in the run directory)
frame_at: null          # also save one PNG frame at this time (s), next to the video
physics: v3             # the physics version (v3 | v2 | v1 | v0); policy=hand_tuned is that version's
# model.<field> / task.<field>: any envs.config ModelConfig / TaskConfig field on top of the version,
# e.g. model.ball.mass=0.057 task.release.height=2.9 (unset fields keep the version's)
hydra:
  run:
    dir: outputs/render/${now:%Y-%m-%d_%H-%M-%S}
