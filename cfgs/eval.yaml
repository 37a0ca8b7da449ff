# python eval.py checkpoint=<run_dir>/checkpoint.pt [episodes=10] [video=true] [task=<suite/task>] [viz=true]
defaults:
  - eval_schema
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

checkpoint: ???
episodes: 10
video: false
task: null  # evaluate on another task with the same observation and action shapes
device: auto
backend: auto  # auto | egl | osmesa: how MuJoCo renders here (the run's render.backend is not used; same pixels)
seed: 0  # seeds the env and the policy's draws (policy=sample): a rerun gives the same scores
meta_tasks: 0  # meta-RL checkpoints: tasks per split (0 = all), all rollouts reported
meta_repeats: 1  # meta-RL checkpoints: meta-episodes per task
policy: mean  # mean | sample (draws at the checkpoint step's exploration σ)
viz: false  # also write <run>/viz/: closest_pairs.png, saliency.png, latent_pca.png, viz.json
viz_episodes: 2
viz_pairs: 4
viz_min_gap: null  # null = half an episode
viz_saliency: 6

hydra:
  output_subdir: null
  help:
    template: |
      python eval.py checkpoint=<run_dir>/checkpoint.pt [key=value ...]: evaluate a checkpoint (README.md,
      Evaluation). It takes no config groups: the agent, loss and belief come from the checkpoint, and so does
      the task unless task= names another.

      == Config ==
      $CONFIG
  run:
    dir: .  # eval.json and videos go beside the checkpoint
  sweep:  # eval.py -m: Hydra's multirun.yaml goes to the temp dir, not a multirun/ folder where eval.py was run
    dir: ${oc.env:TMPDIR,/tmp}/srl-eval-multirun/${now:%Y.%m.%d}_${now:%H%M%S}
    subdir: ${hydra.job.num}
