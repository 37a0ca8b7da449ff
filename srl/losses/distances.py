"""Closed-form distances between the latent model's diagonal Gaussians."""
from __future__ import annotations

from torch import Tensor


def gaussian_w2(mu_i: Tensor, sigma_i: Tensor, mu_j: Tensor, sigma_j: Tensor, per_dim: bool = False) -> Tensor:
    """W2 of N(μ_i, diag σ_i²) and N(μ_j, diag σ_j²) (rows of (N, D)): (N,), or (N, D) per coordinate."""
    # For diagonal Gaussians W2² = ‖μ_i − μ_j‖² + ‖σ_i − σ_j‖², the sum of the 1-d W2² of each coordinate.
    squared = (mu_i - mu_j).pow(2) + (sigma_i - sigma_j).pow(2)  # (N, D)
    return (squared if per_dim else squared.sum(-1)).sqrt()
