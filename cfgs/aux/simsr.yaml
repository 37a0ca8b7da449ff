# SimSR (Zang et al. 2022); SPEC §3.
defaults:
  - /schema/aux/simsr@_here_
  - _self_

name: simsr
coef: 1.0
