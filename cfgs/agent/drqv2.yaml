# DrQ-v2 (Yarats et al. 2021), SPEC §1.
defaults:
  - /schema/agent/drqv2@_here_
  - _self_

name: drqv2
lr: 1e-4
feature_dim: 50
hidden_dim: 1024
critic_target_tau: 0.01
stddev_clip: 0.3
nstep: 3
batch_size: 256
update_every_steps: 2
num_expl_steps: 2000
num_seed_frames: 4000
