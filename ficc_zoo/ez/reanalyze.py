"""Reanalysis: fresh value and policy targets for a sampled batch from the target network.

All value targets bootstrap from the target network's value of o_{t+k+td}; the policy targets of the
first ``reanalyze_ratio`` of the samples come from a new batched search (with root noise, as in
EfficientZero) run with the target network at every valid o_{t+k}; the rest keep the visit
distributions stored at self-play time. Every distinct observation runs through the network once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .config import EZConfig
from .networks import EZNetwork, InitialOutput
from .replay import ReplayBuffer, ReplayView, Sample
from .search import run_search
from .targets import plan_targets

#: Observations per target-network forward pass (bounds peak memory).
INFERENCE_CHUNK = 1024


@dataclass
class Batch:
    """A training batch (numpy); B samples, K unroll steps."""

    obs: np.ndarray  # (B, K+1, *obs_shape) uint8 images or float32 vectors
    actions: np.ndarray  # (B, K) int64
    mask: np.ndarray  # (B, K+1) float32: o_{t+k} exists
    policy_mask: np.ndarray  # (B, K+1) float32
    target_value: np.ndarray  # (B, K+1) float32
    target_value_prefix: np.ndarray  # (B, K) float32
    target_policy: np.ndarray  # (B, K+1, A) float32
    weights: np.ndarray  # (B,) float32 importance weights
    ids: np.ndarray  # (B,) int64 global transition ids


@torch.no_grad()
def _infer(net: EZNetwork, obs: np.ndarray) -> InitialOutput:
    outs = [
        net.initial(torch.from_numpy(obs[i : i + INFERENCE_CHUNK]))
        for i in range(0, len(obs), INFERENCE_CHUNK)
    ]
    return InitialOutput(
        value=torch.cat([o.value for o in outs]),
        value_logits=torch.cat([o.value_logits for o in outs]),
        policy_logits=torch.cat([o.policy_logits for o in outs]),
        hidden=torch.cat([o.hidden for o in outs]),
    )


def make_batch(
    buffer: ReplayBuffer | ReplayView,
    sample: Sample,
    cfg: EZConfig,
    target_net: EZNetwork,
    num_actions: int,
    rng: np.random.Generator,
) -> Batch:
    """Targets for ``sample`` from a buffer or a :meth:`~ReplayBuffer.view` of it (``target_net`` in eval mode)."""
    plan = plan_targets(buffer.blocks, sample, cfg, buffer.next_id, num_actions, rng)
    b_count, k1 = plan.mask.shape
    block_of = np.repeat(sample.blocks[:, None], k1, axis=1)
    obs = buffer.observations(block_of.ravel(), plan.obs_positions.ravel())
    obs = obs.reshape(b_count, k1, *obs.shape[1:])

    n_re = round(b_count * cfg.reanalyze_ratio)
    root_sel = plan.policy_mask.astype(bool).copy()
    root_sel[n_re:] = False
    boot_sel = plan.bootstrap_positions >= 0
    # One network pass per distinct (block, position): bootstrap observations and search roots.
    keys: dict[tuple[int, int], int] = {}
    for sel, pos in ((boot_sel, plan.bootstrap_positions), (root_sel, plan.obs_positions)):
        for i, k in zip(*np.nonzero(sel)):
            keys.setdefault((int(block_of[i, k]), int(pos[i, k])), len(keys))
    values = np.zeros((b_count, k1))
    target_policy = np.zeros((b_count, k1, num_actions), dtype=np.float32)
    if keys:
        kb = np.array([k[0] for k in keys], dtype=np.int64)
        kp = np.array([k[1] for k in keys], dtype=np.int64)
        out = _infer(target_net, buffer.observations(kb, kp))
        key_value = out.value.cpu().numpy().astype(np.float64)
        bi, bk = np.nonzero(boot_sel)
        idx = np.array(
            [keys[(int(block_of[i, k]), int(plan.bootstrap_positions[i, k]))] for i, k in zip(bi, bk)]
        )
        if len(idx):
            values[bi, bk] = key_value[idx]
        ri, rk = np.nonzero(root_sel)
        if len(ri):
            ridx = torch.as_tensor(
                [keys[(int(block_of[i, k]), int(plan.obs_positions[i, k]))] for i, k in zip(ri, rk)],
                dtype=torch.long,
            )
            ridx_dev = ridx.to(out.hidden.device)
            roots = InitialOutput(
                value=out.value[ridx_dev],
                value_logits=out.value_logits[ridx_dev],
                policy_logits=out.policy_logits[ridx_dev],
                hidden=out.hidden[ridx_dev],
            )
            result = run_search(target_net, roots, cfg, rng)
            visits = result.visit_counts.astype(np.float32)
            target_policy[ri, rk] = visits / np.maximum(visits.sum(1, keepdims=True), 1.0)
    # Samples not reanalysed keep their self-play visit distributions.
    for i in range(n_re, b_count):
        block = buffer.blocks[int(sample.blocks[i])]
        for k in range(k1):
            if plan.policy_mask[i, k]:
                target_policy[i, k] = block.policies[plan.obs_positions[i, k]]
    return Batch(
        obs=obs,
        actions=plan.actions,
        mask=plan.mask,
        policy_mask=plan.policy_mask,
        target_value=plan.value_targets(values),
        target_value_prefix=plan.value_prefix,
        target_policy=target_policy,
        weights=sample.weights,
        ids=sample.ids,
    )


__all__ = ["INFERENCE_CHUNK", "Batch", "make_batch"]
