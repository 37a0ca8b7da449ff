# Deep bisimulation for control (Zhang et al. 2021) on the DrQ-v2 backbone; SPEC §3.
defaults:
  - /schema/aux/dbc@_here_
  - _self_

name: dbc
coef: 0.5             # bisim_coef
distance: per_dim     # per_dim | norm
reward_coef: 2.0      # reward decoder MSE relative to the bisimulation term: weight 0.5 x 2 = 1, as DBC's code
decoder_hidden: 512
