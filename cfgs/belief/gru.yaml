# VariBAD recurrent belief (SPEC §6); decoder=false and the critic trains it: RL².
defaults:
  - /schema/belief/gru@_here_
  - _self_

name: gru
dim: 5
hidden_dim: 64
embed_dim: 16
decoder: true
decoder_hidden: 64
p_drop: null      # null = 0.7 on gridworld, else 0.5 (LDM)
kl_weight: 0.1    # KL(q_t || q_{t-1})
state_coef: 0.0   # weight of the next-state reconstruction (VariBAD's decode_state); 0 = rewards only
n_prefixes: 16
lr: 0.001
input: latent      # or state: the env's low-dim state (gridworld, dmc) instead of z
policy_encoder: false  # true: the policy reads a second, critic-trained head (LDM's q_φp); needs decoder
