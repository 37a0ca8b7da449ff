# SDVT Gaussian-mixture belief over K subtasks (SPEC §6).
defaults:
  - /schema/belief/gmm@_here_
  - _self_

name: gmm
dim: 5
hidden_dim: 64
embed_dim: 16
decoder: true
decoder_hidden: 64
p_drop: null
kl_weight: 0.1        # KL(q(z|h,y) || p(z|y))
state_coef: 0.0       # weight of the next-state reconstruction (VariBAD's decode_state); 0 = rewards only
n_prefixes: 16
lr: 0.001
input: latent      # or state: the env's low-dim state (gridworld, dmc) instead of z
n_subtasks: 10        # K; SDVT: the number of training tasks
gumbel_tau: 1.0
cat_coef: 1.0         # KL(q(y|h) || uniform)
occ_coef: 1.0         # occupancy sum_k c_k y_k, c_k = log K e^(k-K); 0 = SDVT-LW
y_mean_momentum: 0.01
policy_encoder: false  # true: the policy reads a second, critic-trained head (LDM's q_φp); needs decoder
