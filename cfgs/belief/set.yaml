# PEARL product-of-Gaussians belief (SPEC §6); decoder=false and the critic trains it: PEARL mode.
defaults:
  - /schema/belief/set@_here_
  - _self_

name: set
dim: 5
hidden_dim: 64
decoder: false
decoder_hidden: 64
p_drop: null
kl_weight: 0.1    # PEARL's kl_lambda: KL(q || N(0, I))
state_coef: 0.0   # weight of the next-state reconstruction (VariBAD's decode_state); 0 = rewards only
n_prefixes: 16
lr: 0.001
input: latent      # or state: the env's low-dim state (gridworld, dmc) instead of z
policy_encoder: false  # true: the policy reads a second, critic-trained head (LDM's q_φp); needs decoder
