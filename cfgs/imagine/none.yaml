# No imaginary tasks.
defaults:
  - /schema/imagine/none@_here_
  - _self_

name: none
