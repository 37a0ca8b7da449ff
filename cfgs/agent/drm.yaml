# DrM (Xu et al. 2024) on the DrQ-v2 backbone, SPEC §4: python train.py agent=drm [aux=srl ...]
# Per-suite values (set them on the command line, e.g. agent.lambda_mode=constant agent.target_lambda=0.5):
#   dmc        the defaults below. The authors' task configs also use max_perturb_factor 0.6 for dog_*,
#              and max_perturb_factor 1.0 with target_lambda 0.5 for reacher_hard.
#   metaworld  lambda_mode constant, target_lambda 0.5 (DrM's Meta-World setting: λ is not gated by β);
#              the authors' Meta-World config also uses max_perturb_factor 0.95.
#   adroit     expectile 0.7 (the authors' Adroit config); otherwise the defaults.
defaults:
  - /schema/agent/drm@_here_
  - _self_

name: drm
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

# Dormant ratio β of the actor's Linear layers on sg(encoder features).
dormant_threshold: 0.025   # dormant: mean |activation| (after the ReLU, where one follows) <= 0.025 x the layer's mean
dormant_every: 10          # updates between measurements (each costs one actor forward); σ, λ use the latest β
target_dormant_ratio: 0.2  # β̂

# Awaken exploration: σ = dormant_stddev_max · sigmoid(dormant_temp · (β − β̂)) until β first drops below β̂
# after num_expl_steps, then max(that, linear(task.stddev_init -> task.stddev_final) over awaken_stddev_duration
# agent steps from that step).
dormant_temp: 10
dormant_stddev_max: 1.0    # SPEC §4 (and the authors' Meta-World code); their DMC code uses 0.8
awaken_stddev_duration: 500000  # SPEC §4; the authors' code restarts the task's own σ schedule (100k steps on easy tasks)

# Perturbation every perturb_every agent steps: θ ← αθ + (1 − α)θ_fresh on the Linear layers of actor,
# critic, critic target and V; α = clip(1 − perturb_rate · β, min_perturb_factor, max_perturb_factor).
perturb_every: 100000
perturb_rate: 2
min_perturb_factor: 0.2
max_perturb_factor: 0.9

# Exploitation: target = λ·V(s') + (1 − λ)·min Q'(s', π(s')), V by expectile regression toward min Q(s, a_buffer)
# of the online critic (as DrM's code).
lambda_mode: dormant       # dormant: λ = target_lambda / (1 + exp(lambda_temp · (β − β̂))) | constant: λ = target_lambda
target_lambda: 0.6
lambda_temp: 50
expectile: 0.9
