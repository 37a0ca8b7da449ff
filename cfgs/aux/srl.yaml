# Weak bisimulation metric (the SRL paper, eqs. 8-11); SPEC §3.
defaults:
  - /schema/aux/srl@_here_
  - _self_

name: srl
coef: 1.0
horizon: 2        # T; ablation {1, 2, 3}, 0 = plain DrQ-v2
mu_c: 0.5
c1: 0.1           # sparse-reward bound, must be <= mu_c / 2
fvar_hidden: 256
target: detach    # detach | ema
ema_tau: 0.05     # only with target=ema
rollout: model    # model | data
