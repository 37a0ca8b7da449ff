# Plain DrQ-v2: no representation loss.
defaults:
  - /schema/aux/none@_here_
  - _self_

name: none
