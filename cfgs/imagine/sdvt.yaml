# SDVT virtual training: compositions y ~ Dirichlet(running mean of y) (needs belief=gmm).
defaults:
  - /schema/imagine/sdvt@_here_
  - _self_

name: sdvt
fraction: 0.5   # share of each batch's real meta-episodes relabeled (0: none)
collect: 0.0    # share of collection meta-episodes acting in an imaginary task
