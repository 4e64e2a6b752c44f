"""G's loss: the retrieval MSE (paper eq. for L_phi)."""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional


def retrieval_loss(retrieval: nn.Module, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the predicted parent G(s_{t+1}, a_t) against s_t (paper eq. for L_phi)."""
    return functional.mse_loss(retrieval(next_obs, action), obs)
