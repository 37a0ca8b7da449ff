# MICo (Castro et al. 2021); SPEC §3.
defaults:
  - /schema/aux/mico@_here_
  - _self_

name: mico
coef: 0.5   # mico_weight
beta: 0.1
