# Latent Dynamics Mixture: rewards decoded from mixtures of n training tasks' beliefs (needs a decoder).
defaults:
  - /schema/imagine/ldm@_here_
  - _self_

name: ldm
fraction: 0.5   # share of each batch's real meta-episodes relabeled (0: none)
collect: 0.0    # share of collection meta-episodes acting in an imaginary task (LDM's mixture workers)
n_mix: 2
beta: 1.0       # 1 = convex mixtures; > 1 extrapolates
