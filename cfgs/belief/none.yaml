# No belief: plain single-task agent.
defaults:
  - /schema/belief/none@_here_
  - _self_

name: none
