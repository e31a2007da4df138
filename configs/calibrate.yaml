# python -m benchmark.analysis.calibrate [rollouts=60] [out=results/calibration.json]
# Contact and launcher parameters searched on a grid (every combination of `axes`) at a
# converged physics step, each candidate scored against what the thesis reports:
#   (a) expert_init under default noise makes 1 to 3 catches on average, >= 1/3 of rollouts >= 2
#   (b) a ball dropped 1 m onto the floor or into the still funnel rebounds < 2 cm ([thesis] 5.2)
#   (c) a ball landing 3 cm off the funnel's axis settles on it within the pattern's hold time
#   (d) the 99th percentile of the funnel's acceleration <= 10 g (the thesis: up to 8 g)
# Resumable: candidates already in `out` (same rollouts and seed) are not run again.
defaults:
  - calibrate_schema   # benchmark.analysis.schemas.CalibrateConfig
  - noise: default
  - _self_
base:                   # every candidate: this physics version with these ModelConfig overrides
  physics_version: v0
  physics: {timestep: 0.0005, substeps: 4, integrator: Euler}
# each axis: {field: a dotted field of the model (envs.config.ModelConfig) or of the task (task.*), and
# values: [...]}; "contact.solref" sets ball, funnel and floor solref together (time constant s,
# damping ratio). Ranges: 75 mm sand-filled balls of 50-67 g do not bounce (damping ratio >= 1),
# their shells are stiff (time constants of milliseconds), friction of a fabric-like shell on
# a plastic funnel is 0.3-1.0; the launcher's release time is a detection latency of 0.15-0.19 s.
axes:
  - {field: contact.solref, values: [[0.01, 1.0], [0.0125, 1.0], [0.015, 1.0], [0.0175, 1.0], [0.0125, 1.5], [0.015, 1.5]]}
  - {field: funnel.friction, values: [[1.0, 0.005, 0.0001], [0.7, 0.005, 0.0001]]}
  - {field: ball.friction, values: [[0.0001, 0.0001, 0.05], [0.0001, 0.0001, 0.005]]}
  - {field: task.release.time, values: [-0.17]}
rollouts: 60            # noisy expert_init rollouts for (a)
duration: 10.0
seed: 0
acc_policies: [expert_init, hand_tuned@v0]   # (d): the arm motion of these, noise-free
acc_seconds: 5.0
settle_tolerance: 0.005 # m off the axis that counts as settled, for (c)
hold_time: null         # s for (c); null: T/2 - t1 of expert_init's cyclic pattern (catch to throw)
choose: true            # write the chosen candidate into the JSON (the default is set by hand in envs/config.py)
num_threads: null
out: results/calibration.json
hydra:
  run:
    dir: outputs/calibrate/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
