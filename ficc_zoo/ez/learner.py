"""The EfficientZero learner: 5-step unroll, all losses and weights, gradient tricks, optimiser schedule.

Per sample, with masks for positions past the data:

    L = 1 * sum_{k=1..K} CE(value_prefix_k) + 0.25 * sum_{k=0..K} CE(value_k)
        + 1 * sum_{k=0..K} CE(policy_k) + 2 * sum_{k=1..K} -cos(P(proj(s_hat_k)), sg[proj(R(o_{t+k}))])

weighted by the PER importance weight and averaged; the gradient through the latent state is halved
at every unroll step, the total gradient is scaled by 1/K, clipped to norm 5, then SGD (momentum 0.9,
weight decay 1e-4). New priorities |V_0 - z_0| + eps go back to the buffer. The target network is a copy
refreshed every ``target_update_interval`` steps; the self-play copy every ``selfplay_update_interval``.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from ..augment import AugmentConfig, Augmenter
from .config import EZConfig
from .networks import EZNetwork
from .reanalyze import Batch
from .transforms import support_to_scalar, value_to_target


def _ce(logits: Tensor, target: Tensor) -> Tensor:
    return -(target * F.log_softmax(logits, dim=-1)).sum(-1)


def lr_factor(cfg: EZConfig, step: int) -> float:
    """Multiplier of the base learning rates at learner step ``step`` (0-based)."""
    if cfg.lr_schedule == "constant":
        return 1.0
    if cfg.lr_warmup_steps > 0 and step < cfg.lr_warmup_steps:
        return (step + 1) / cfg.lr_warmup_steps
    return cfg.lr_decay_rate if step >= cfg.lr_decay_steps else 1.0


class Learner:
    """Owns the online, target and self-play networks and the optimiser."""

    def __init__(
        self,
        cfg: EZConfig,
        net: EZNetwork,
        pretrained: set[str] | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):
        self.cfg = cfg
        self.device = torch.device(device)
        self.net = net.to(self.device).train()
        self.target_net = copy.deepcopy(net).eval()
        self.selfplay_net = copy.deepcopy(net).eval()
        for p in (*self.target_net.parameters(), *self.selfplay_net.parameters()):
            p.requires_grad_(False)
        pretrained = pretrained or set()
        groups = [
            {
                "params": [p for n, p in net.named_parameters() if n not in pretrained],
                "lr": cfg.lr,
                "base_lr": cfg.lr,
            },
        ]
        pre = [p for n, p in net.named_parameters() if n in pretrained]
        if pre:
            groups.append({"params": pre, "lr": cfg.lr_pretrained, "base_lr": cfg.lr_pretrained})
        self.optimizer: torch.optim.Optimizer
        if cfg.optimizer == "sgd":
            self.optimizer = torch.optim.SGD(
                groups, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay
            )
        else:
            self.optimizer = torch.optim.Adam(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.seed = seed
        aug = AugmentConfig(pad=cfg.aug_pad, intensity=cfg.aug_intensity)
        self.augment = Augmenter(aug, seed) if cfg.augmentation and not cfg.is_vector else None
        self.step = 0

    # -- one update -------------------------------------------------------------------------------
    def _to(self, x: np.ndarray, dtype: torch.dtype | None = None) -> Tensor:
        # Batches from Ray arrive as read-only views of the object store; torch wants writable memory.
        x = np.ascontiguousarray(x) if x.flags.writeable else np.array(x)
        t = torch.from_numpy(x)
        return t.to(self.device, dtype=dtype) if dtype is not None else t.to(self.device)

    def _aug(self, x: Tensor) -> Tensor:
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        return self.augment(x) if self.augment is not None else x

    def train_step(self, batch: Batch) -> tuple[np.ndarray, dict[str, float]]:
        """One SGD step; returns the new priorities of the batch's samples and scalars to log."""
        cfg, net = self.cfg, self.net
        support = cfg.value_support
        k_len = cfg.unroll_steps
        for group in self.optimizer.param_groups:
            group["lr"] = group["base_lr"] * lr_factor(cfg, self.step)
        if self.augment is not None:
            # Reseeded from (seed, step) so that a resumed run draws the same augmentations.
            self.augment.reseed(self.seed * 1_000_003 + self.step)

        obs = self._to(batch.obs)
        b = obs.shape[0]
        actions = self._to(batch.actions)
        mask = self._to(batch.mask)
        pmask = self._to(batch.policy_mask)
        weights = self._to(batch.weights)
        t_value = value_to_target(self._to(batch.target_value), support)
        t_prefix = value_to_target(self._to(batch.target_value_prefix), support)
        t_policy = self._to(batch.target_policy)

        x0 = self._aug(obs[:, 0])
        with torch.no_grad():
            # Consistency targets: the online network's projection of R(o_{t+k}), each side its own augmentation.
            targets = self._aug(obs[:, 1:].flatten(0, 1))
            target_proj = net.project(net.representation(targets), with_head=False).unflatten(0, (b, k_len))

        hidden = net.representation(x0)
        policy, value = net.predict(hidden)
        value_scalar = support_to_scalar(value.detach(), support)
        value_loss = _ce(value, t_value[:, 0]) * mask[:, 0]
        policy_loss = _ce(policy, t_policy[:, 0]) * pmask[:, 0]
        prefix_loss = torch.zeros_like(value_loss)
        consistency = torch.zeros_like(value_loss)
        lstm = net.initial_lstm(b)
        for k in range(1, k_len + 1):
            hidden, lstm, prefix = net.dynamics_step(hidden, lstm, actions[:, k - 1])
            policy, value = net.predict(hidden)
            proj = net.project(hidden, with_head=True)
            consistency = consistency - F.cosine_similarity(proj, target_proj[:, k - 1], dim=-1) * mask[:, k]
            value_loss = value_loss + _ce(value, t_value[:, k]) * mask[:, k]
            policy_loss = policy_loss + _ce(policy, t_policy[:, k]) * pmask[:, k]
            prefix_loss = prefix_loss + _ce(prefix, t_prefix[:, k - 1]) * mask[:, k]
            if hidden.requires_grad:
                hidden.register_hook(lambda g: g * cfg.hidden_grad_scale)
            if k % cfg.lstm_horizon == 0:
                lstm = net.initial_lstm(b)
        loss = (
            cfg.value_prefix_loss_weight * prefix_loss
            + cfg.value_loss_weight * value_loss
            + cfg.policy_loss_weight * policy_loss
            + cfg.consistency_loss_weight * consistency
        )
        weighted = (weights * loss).mean()
        self.optimizer.zero_grad(set_to_none=True)
        # EfficientZero scales the gradient (not the reported loss) by 1 / K.
        (weighted / k_len).backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        self.optimizer.step()
        self.step += 1
        if self.step % cfg.target_update_interval == 0:
            self.target_net.load_state_dict(net.state_dict())
        if self.step % cfg.selfplay_update_interval == 0:
            self.selfplay_net.load_state_dict(net.state_dict())

        t0 = self._to(batch.target_value[:, 0])
        priorities = ((value_scalar - t0).abs() + cfg.priority_eps).cpu().numpy()
        metrics = {
            "loss/total": float(weighted.detach()),
            "loss/value": float(value_loss.mean().detach()),
            "loss/value_prefix": float(prefix_loss.mean().detach()),
            "loss/policy": float(policy_loss.mean().detach()),
            "loss/consistency": float(consistency.mean().detach()),
            "train/grad_norm": float(grad_norm),
            "train/lr": float(self.optimizer.param_groups[0]["lr"]),
            "train/target_value": float(batch.target_value[:, 0].mean()),
            "train/pred_value": float(value_scalar.mean()),
        }
        return priorities, metrics

    # -- action map (FICC) ------------------------------------------------------------------------
    def set_action_map(self, mapping: dict[int, int]) -> None:
        for n in (self.net, self.target_net, self.selfplay_net):
            n.set_action_map(mapping)

    # -- persistence ------------------------------------------------------------------------------
    def state(self) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """Tensors (for safetensors) and JSON-able values that restore this learner exactly."""
        tensors: dict[str, Tensor] = {}
        for prefix, module in (
            ("online.", self.net),
            ("target.", self.target_net),
            ("selfplay.", self.selfplay_net),
        ):
            for k, v in module.state_dict().items():
                tensors[prefix + k] = v.detach().cpu().clone()
        opt = self.optimizer.state_dict()
        opt_meta: dict[str, Any] = {"param_groups": opt["param_groups"], "state": {}}
        for idx, st in opt["state"].items():
            meta = {}
            for name, value in st.items():
                if torch.is_tensor(value):
                    tensors[f"optim.{idx}.{name}"] = value.detach().cpu().clone()
                else:
                    meta[name] = value
            opt_meta["state"][str(idx)] = meta
        return tensors, {"step": self.step, "optimizer": opt_meta}

    def load_state(self, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
        for prefix, module in (
            ("online.", self.net),
            ("target.", self.target_net),
            ("selfplay.", self.selfplay_net),
        ):
            module.load_state_dict({k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)})
        opt_meta = meta["optimizer"]
        state: dict[int, dict[str, Any]] = {}
        for key, value in tensors.items():
            if key.startswith("optim."):
                _, idx, name = key.split(".", 2)
                # A copy: optimiser buffers are updated in place and must not alias the caller's tensors.
                state.setdefault(int(idx), {})[name] = value.to(self.device, copy=True)
        for idx, extra in opt_meta["state"].items():
            state.setdefault(int(idx), {}).update(extra)
        self.optimizer.load_state_dict({"state": state, "param_groups": opt_meta["param_groups"]})
        self.step = int(meta["step"])


__all__ = ["Learner", "lr_factor"]
