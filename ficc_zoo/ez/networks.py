"""EfficientZero networks: representation, dynamics with the value-prefix LSTM, prediction, SimSiam heads.

The image variant reuses :class:`ficc_zoo.nets.Representation` and :class:`ficc_zoo.nets.Dynamics` under
the attribute names ``representation`` and ``dynamics``, so a FICC checkpoint's tensors of those names load
unchanged (:meth:`EZNetwork.load_ficc`). The dynamics' action input is either EfficientZero's one constant
plane a/A or, after FICC pretraining, the ``code_dim`` planes of the frozen codebook embedding of the code
that the action adapter maps the action to. The vector variant (CartPole) swaps convs for MLPs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from ..nets import MLP, Dynamics, Representation, ResidualBlock
from .config import EZConfig
from .transforms import support_to_scalar

LSTMState = tuple[Tensor, Tensor]


@dataclass
class InitialOutput:
    """Prediction at a root: value (N,), policy logits (N, A), latent state, plus raw value logits."""

    value: Tensor
    value_logits: Tensor
    policy_logits: Tensor
    hidden: Tensor


@dataclass
class RecurrentStep:
    """One dynamics step: next state, LSTM state, value-prefix / value / policy logits."""

    hidden: Tensor
    lstm: LSTMState
    value_prefix_logits: Tensor
    value_logits: Tensor
    policy_logits: Tensor


def _head(sizes: list[int], momentum: float) -> nn.Sequential:
    """An MLP head whose last Linear starts at zero (EfficientZero's init for value/policy/prefix)."""
    mlp = MLP(sizes, bn_momentum=momentum)
    last = mlp[-1]
    assert isinstance(last, nn.Linear)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return mlp


class ConvHead(nn.Module):
    """1x1 conv -> BN -> ReLU -> flatten -> MLP [hidden] -> out (zero-initialised last layer)."""

    def __init__(self, channels: int, reduced: int, flat_size: int, hidden: int, out: int, momentum: float):
        super().__init__()
        self.conv = nn.Conv2d(channels, reduced, kernel_size=1)
        self.bn = nn.BatchNorm2d(reduced, momentum=momentum)
        self.mlp = _head([flat_size, hidden, out], momentum)

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(F.relu(self.bn(self.conv(x))).flatten(1))


class EZNetwork(nn.Module):
    """The EfficientZero agent network for ``num_actions`` discrete actions.

    ``action_codes`` > 0 builds the FICC variant: the dynamics takes ``action_codes``-dim embeddings from
    a frozen codebook (buffer ``action_codebook`` (K, D)) selected by ``action_to_code`` (A,), which the
    fine-tuning loop rewrites whenever the action adapter is rebuilt.
    """

    representation: nn.Module
    dynamics: nn.Module
    action_codebook: Tensor
    action_to_code: Tensor

    def __init__(self, config: EZConfig, num_actions: int, num_codes: int = 0, code_dim: int = 0):
        super().__init__()
        self.config = config
        self.num_actions = num_actions
        self.latent_actions = code_dim > 0
        cfg, m = config, config.bn_momentum
        support = config.support_size
        if config.is_vector:
            self.representation = _VectorRepresentation(cfg)
            self.dynamics = _VectorDynamics(cfg, code_dim if self.latent_actions else num_actions)
            flat = cfg.state_dim
            self.prefix_in: nn.Module = nn.Identity()
            self.prediction: nn.Module = nn.Identity()
            self.value_head: nn.Module = _head([flat, cfg.head_hidden, support], m)
            self.policy_head: nn.Module = _head([flat, cfg.head_hidden, num_actions], m)
            prefix_flat = flat
        else:
            s = config.state_size
            c = config.channels
            self.representation = Representation(cfg.obs.channels, c, cfg.stem_channels, cfg.repr_blocks, m)
            self.dynamics = Dynamics(c, code_dim if self.latent_actions else 1, cfg.dyn_blocks, m)
            prefix_flat = cfg.reduced_channels * s * s
            self.prefix_in = nn.Sequential(
                nn.Conv2d(c, cfg.reduced_channels, kernel_size=1),
                nn.BatchNorm2d(cfg.reduced_channels, momentum=m),
                nn.ReLU(),
                nn.Flatten(1),
            )
            self.prediction = nn.Sequential(
                *[ResidualBlock(c, bn_momentum=m) for _ in range(cfg.pred_blocks)]
            )
            self.value_head = ConvHead(c, cfg.reduced_channels, prefix_flat, cfg.head_hidden, support, m)
            self.policy_head = ConvHead(c, cfg.reduced_channels, prefix_flat, cfg.head_hidden, num_actions, m)
            flat = c * s * s
        self.lstm = nn.LSTM(prefix_flat, cfg.lstm_hidden)
        self.prefix_bn = nn.BatchNorm1d(cfg.lstm_hidden, momentum=m)
        self.prefix_head = _head([cfg.lstm_hidden, cfg.head_hidden, support], m)
        self.projection = MLP(
            [flat, cfg.proj_hidden, cfg.proj_hidden, cfg.proj_out], last_bn=True, bn_momentum=m
        )
        self.projection_head = MLP([cfg.proj_out, cfg.pred_hidden, cfg.proj_out], bn_momentum=m)
        if self.latent_actions:
            self.register_buffer("action_codebook", torch.zeros(num_codes, code_dim))
            self.register_buffer("action_to_code", torch.arange(num_actions, dtype=torch.long) % num_codes)

    # -- parts ----------------------------------------------------------------------------------
    def _as_input(self, obs: Tensor) -> Tensor:
        p = next(self.parameters())
        x = obs.to(device=p.device)
        return x.to(p.dtype) / 255.0 if x.dtype == torch.uint8 else x.to(p.dtype)

    def represent(self, obs: Tensor) -> Tensor:
        return self.representation(self._as_input(obs))

    def action_input(self, actions: Tensor, batch_shape: Tensor) -> Tensor:
        """What D consumes for real actions (N,): a/A plane, one-hot, or codebook embedding planes."""
        actions = actions.to(batch_shape.device).long()
        if self.latent_actions:
            emb = self.action_codebook[self.action_to_code[actions]]
            if self.config.is_vector:
                return emb
            s = batch_shape.shape[-1]
            return emb[:, :, None, None].expand(-1, -1, s, s)
        if self.config.is_vector:
            return F.one_hot(actions, self.num_actions).to(batch_shape.dtype)
        s = batch_shape.shape[-1]
        plane = (actions.to(batch_shape.dtype) / self.num_actions)[:, None, None, None]
        return plane.expand(-1, 1, s, s)

    def predict(self, hidden: Tensor) -> tuple[Tensor, Tensor]:
        """(policy logits, value logits) of latent states."""
        x = self.prediction(hidden)
        return self.policy_head(x), self.value_head(x)

    def initial_lstm(self, batch: int) -> LSTMState:
        p = next(self.parameters())
        z = torch.zeros(1, batch, self.config.lstm_hidden, device=p.device, dtype=p.dtype)
        return (z, z.clone())

    def dynamics_step(
        self, hidden: Tensor, lstm: LSTMState, actions: Tensor
    ) -> tuple[Tensor, LSTMState, Tensor]:
        """D with the value-prefix head: (next state, next LSTM state, value-prefix logits)."""
        nxt = self.dynamics(hidden, self.action_input(actions, hidden))
        out, lstm = self.lstm(self.prefix_in(nxt).unsqueeze(0), lstm)
        prefix = self.prefix_head(F.relu(self.prefix_bn(out.squeeze(0))))
        return nxt, lstm, prefix

    def initial(self, obs: Tensor) -> InitialOutput:
        hidden = self.represent(obs)
        policy, value = self.predict(hidden)
        return InitialOutput(support_to_scalar(value, self.config.value_support), value, policy, hidden)

    def recurrent(self, hidden: Tensor, lstm: LSTMState, actions: Tensor) -> RecurrentStep:
        nxt, lstm, prefix = self.dynamics_step(hidden, lstm, actions)
        policy, value = self.predict(nxt)
        return RecurrentStep(nxt, lstm, prefix, value, policy)

    def project(self, hidden: Tensor, with_head: bool) -> Tensor:
        """SimSiam: projection (+ prediction head for the online branch) of flattened states."""
        z = self.projection(hidden.flatten(1))
        return self.projection_head(z) if with_head else z

    # -- FICC -----------------------------------------------------------------------------------
    def set_action_map(self, mapping: dict[int, int] | np.ndarray) -> None:
        """Point each real action at its latent code (the adapter's M)."""
        if not self.latent_actions:
            raise RuntimeError("set_action_map needs a network built with latent actions (code_dim > 0)")
        if isinstance(mapping, dict):
            arr = np.array([mapping[a] for a in range(self.num_actions)], dtype=np.int64)
        else:
            arr = np.asarray(mapping, dtype=np.int64)
        self.action_to_code.copy_(torch.from_numpy(arr).to(self.action_to_code.device))

    def pretrained_parameter_names(self) -> list[str]:
        """Parameters that a FICC checkpoint initialises (trained with ``lr_pretrained``)."""
        return [n for n, _ in self.named_parameters() if n.startswith(("representation.", "dynamics."))]

    def load_ficc(self, ficc_state: dict[str, Tensor]) -> list[str]:
        """Copy ``representation.*``, ``dynamics.*`` and the codebook from a FICC state dict; returns the keys."""
        own = self.state_dict()
        loaded = []
        for key, value in ficc_state.items():
            if key.startswith(("representation.", "dynamics.")):
                if key not in own or own[key].shape != value.shape:
                    from ..errors import CheckpointError

                    raise CheckpointError(
                        f"FICC tensor {key} {tuple(value.shape)} does not fit the EfficientZero network; "
                        "build the EZConfig from the model's FICCConfig (EZConfig.preset(..., ficc=cfg))"
                    )
                own[key] = value
                loaded.append(key)
        if self.latent_actions:
            own["action_codebook"] = ficc_state["vq.codebook.weight"].to(own["action_codebook"].dtype)
        self.load_state_dict(own)
        return loaded


class _VectorRepresentation(nn.Module):
    def __init__(self, cfg: EZConfig):
        super().__init__()
        self.net = MLP(
            [cfg.vector_obs_dim, cfg.mlp_hidden, cfg.state_dim], last_bn=True, bn_momentum=cfg.bn_momentum
        )

    def forward(self, obs: Tensor) -> Tensor:
        return F.relu(self.net(obs.flatten(1)))


class _VectorDynamics(nn.Module):
    """MLP dynamics with a residual to the state, the MLP analogue of EfficientZero's conv dynamics."""

    def __init__(self, cfg: EZConfig, action_dim: int):
        super().__init__()
        self.fc = nn.Linear(cfg.state_dim + action_dim, cfg.mlp_hidden)
        self.bn = nn.BatchNorm1d(cfg.mlp_hidden, momentum=cfg.bn_momentum)
        self.out = nn.Linear(cfg.mlp_hidden, cfg.state_dim)
        self.bn_out = nn.BatchNorm1d(cfg.state_dim, momentum=cfg.bn_momentum)

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        x = F.relu(self.bn(self.fc(torch.cat([state, action], dim=1))))
        return F.relu(self.bn_out(self.out(x)) + state)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = ["EZNetwork", "InitialOutput", "LSTMState", "RecurrentStep", "count_parameters"]
