"""Glue between :class:`~ficc_zoo.ez.networks.EZNetwork` and the batched MCTS of :mod:`ficc_zoo.ez.mcts`."""

from __future__ import annotations

import numpy as np
import torch

from .config import EZConfig
from .mcts import MCTSConfig, RecurrentOutput, SearchResult, batched_search, dirichlet_noise
from .networks import EZNetwork, InitialOutput, LSTMState
from .transforms import support_to_scalar


def mcts_config(cfg: EZConfig) -> MCTSConfig:
    return MCTSConfig(
        num_simulations=cfg.num_simulations,
        discount=cfg.discount,
        pb_c_base=cfg.pb_c_base,
        pb_c_init=cfg.pb_c_init,
        root_dirichlet_alpha=cfg.root_dirichlet_alpha,
        root_exploration_fraction=cfg.root_exploration_fraction,
        lstm_horizon=cfg.lstm_horizon,
    )


@torch.no_grad()
def initial_inference(net: EZNetwork, obs: torch.Tensor | np.ndarray) -> InitialOutput:
    """R + prediction in eval mode (BatchNorm uses running statistics: batch size must not matter)."""
    x = torch.as_tensor(obs)
    return net.initial(x)


@torch.no_grad()
def run_search(
    net: EZNetwork, root: InitialOutput, cfg: EZConfig, rng: np.random.Generator | None
) -> SearchResult:
    """Batched MCTS from the roots of an initial inference; ``rng`` adds root Dirichlet noise (None: none)."""
    support = cfg.value_support

    def recurrent_fn(hidden: torch.Tensor, lstm: LSTMState, actions: np.ndarray) -> RecurrentOutput:
        step = net.recurrent(hidden, lstm, torch.from_numpy(np.ascontiguousarray(actions)))
        return RecurrentOutput(
            value=support_to_scalar(step.value_logits, support).cpu().numpy(),
            value_prefix=support_to_scalar(step.value_prefix_logits, support).cpu().numpy(),
            policy_logits=step.policy_logits.cpu().numpy(),
            hidden=step.hidden,
            lstm=step.lstm,
        )

    b = root.hidden.shape[0]
    noise = None
    if rng is not None:
        noise = dirichlet_noise(rng, b, net.num_actions, cfg.root_dirichlet_alpha)
    return batched_search(
        root.value.cpu().numpy(),
        np.zeros(b),
        root.policy_logits.cpu().numpy(),
        root.hidden,
        net.initial_lstm(b),
        recurrent_fn,
        mcts_config(cfg),
        noise=noise,
    )


__all__ = ["initial_inference", "mcts_config", "run_search"]
