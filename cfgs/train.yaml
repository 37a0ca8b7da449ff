# python train.py [task=dmc/reacher_hard] [aux=srl] [agent=drm] [key=value ...]; `--help` lists every group's options
# meta-RL: python train.py task=gridworld/7 meta.rollouts=4 belief=gru [imagine=ldm]
defaults:
  - train_schema
  - agent: drqv2
  - aux: srl
  - task: dmc/reacher_hard
  - belief: none
  - imagine: none
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

seed: 1
device: auto
precision: fp32
eval_policy: mean  # mean | sample: evaluations draw from the policy at the step's σ
compile: false  # torch.compile the actor and critic MLPs; not faster on CPU (README, Precision and speed)
num_train_frames: null  # null = the task's schedule (DMC: easy 1.1M, medium 3.1M, hard 30.1M frames)
eval_every_frames: 10000
num_eval_episodes: 10
checkpoint_every_frames: 10000
log_every_updates: 100
save_video: true
resume: null

hydra:
  output_subdir: null  # config.yaml is written by srl after validation, never over an existing run
  help:
    template: |
      python train.py [group=option ...] [key=value ...]: train an agent (README.md, Training).

      == Configuration groups ==
      Choose an option of agent, aux, belief, imagine or task (task=<suite>/<name>, e.g. task=dmc/walker_walk).
      schema/* hold each option's dataclass schema and suites each suite's defaults: neither is an option.

      $APP_CONFIG_GROUPS

      == Config ==
      Override any key (key=value, e.g. agent.batch_size=64); after a group option its own keys show here.

      $CONFIG
  run:
    dir: ${run_dir:${resume},runs/${now:%Y.%m.%d}/${now:%H%M%S}_${slug:${task.name}}_${aux.name}_s${seed}}
  sweep:
    dir: runs/sweeps/${now:%Y.%m.%d}_${now:%H%M%S}
    # not the job number: a grid rerun into its sweep dir with more values (aux=none,srl -> none,srl,dbc) resumes
    # the runs it has (README, Sweeps)
    subdir: ${slug:${task.name}}_${agent.name}_${aux.name}_s${seed}_${digest:${hydra.job.override_dirname}}
