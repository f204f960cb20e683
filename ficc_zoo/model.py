"""The FICC world model: R, D, the Latent Action Generator with VQ, decoders, and the objective.

Objective (Eq. 1-2 with the unroll of Appendix D.2), for a window o_0..o_T:

    s_t = R(o_t)                      t = 0..T
    z_t = VQ(LAG(s_t, s_{t+1}))       t = 0..T-1
    s_hat_0 = s_0,  s_hat_{t+1} = D(s_hat_t, z_t)
    L = sum_t [ -cos(s_hat_{t+1}, sg[s_{t+1}])        (forward-inverse cycle consistency)
                - ln p(o_{t+1} - o_t | s_hat_t, z_t)  (difference reconstruction)
                - ln p(o_t | s_hat_t)                 (observation reconstruction)
                + alpha * L_vq,t ]                    (codebook + beta * commitment)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .config import FICCConfig
from .nets import MLP, Decoder, Dynamics, Representation, ResidualBlock, conv3x3

if TYPE_CHECKING:
    from collections.abc import Callable


@dataclass
class LatentAction:
    """What the LAG infers for a transition."""

    #: Code index in [0, K) (argmin distance; for LAG-D the nearest code is still reported).
    code: Tensor
    #: The latent action fed to D: the codebook embedding e_code, or z_e for LAG-D.
    embedding: Tensor
    #: The pre-quantisation LAG output z_e.
    pre_quant: Tensor


@dataclass
class FICCLoss:
    """Every term of the objective, already weighted, plus diagnostics (detached)."""

    total: Tensor
    consistency: Tensor
    obs: Tensor
    diff: Tensor
    vq: Tensor
    codebook: Tensor
    commitment: Tensor
    state_l1: Tensor
    perplexity: Tensor
    #: (B, T) code indices of the window's transitions.
    codes: Tensor

    def scalars(self) -> dict[str, float]:
        """Loss terms as floats, for logging."""
        names = (
            "total",
            "consistency",
            "obs",
            "diff",
            "vq",
            "codebook",
            "commitment",
            "state_l1",
            "perplexity",
        )
        return {n: float(getattr(self, n).detach()) for n in names}


class VectorQuantizer(nn.Module):
    """Nearest-neighbour VQ (van den Oord et al.) with a straight-through estimator.

    The codebook receives gradient only from the codebook term ``||sg[z_e] - e||^2``: the straight-through
    output ``z_e + sg[e - z_e]`` passes gradient to z_e alone.
    """

    def __init__(self, num_codes: int, dim: int, dead_code_reset: bool = False, usage_decay: float = 0.99):
        super().__init__()
        self.codebook = nn.Embedding(num_codes, dim)
        nn.init.uniform_(self.codebook.weight, -1.0 / num_codes, 1.0 / num_codes)
        self.dead_code_reset = dead_code_reset
        self.usage_decay = usage_decay
        # Running share of assignments per code; only read when dead-code reset is on.
        self.usage: Tensor
        self.register_buffer("usage", torch.full((num_codes,), 1.0 / num_codes))

    def nearest(self, z_e: Tensor) -> Tensor:
        e = self.codebook.weight
        dist = z_e.pow(2).sum(-1, keepdim=True) - 2 * z_e @ e.t() + e.pow(2).sum(-1)
        return dist.argmin(dim=-1)

    @torch.no_grad()
    def _reset_dead_codes(self, z_e: Tensor, codes: Tensor) -> None:
        """Move codes that fell out of use onto random encoder outputs (codebook expiry).

        Without it, codes initialised far from the encoder outputs are never selected and never move,
        and the codebook collapses onto a handful of codes. Under DDP, usage is summed over ranks and
        rank 0's choice is broadcast, so every replica keeps the same codebook.
        """
        import torch.distributed as dist

        k = self.codebook.num_embeddings
        counts = torch.bincount(codes, minlength=k).to(self.usage.dtype)
        distributed = dist.is_available() and dist.is_initialized()
        if distributed:
            dist.all_reduce(counts)
        self.usage.mul_(self.usage_decay).add_(counts / counts.sum().clamp_min(1), alpha=1 - self.usage_decay)
        dead = self.usage < 0.1 / k
        if bool(dead.any()):
            pick = torch.randint(len(z_e), (int(dead.sum()),), device=z_e.device)
            self.codebook.weight[dead] = z_e[pick].to(self.codebook.weight.dtype)
            self.usage[dead] = 1.0 / k
            if distributed:
                dist.broadcast(self.codebook.weight, 0)

    def forward(self, z_e: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        codes = self.nearest(z_e)
        if self.training and self.dead_code_reset:
            self._reset_dead_codes(z_e.detach(), codes)
            codes = self.nearest(z_e)
        e = self.codebook(codes)
        codebook_loss = (e - z_e.detach()).pow(2).sum(-1).mean()
        commitment_loss = (z_e - e.detach()).pow(2).sum(-1).mean()
        z_q = z_e + (e - z_e).detach()
        return z_q, codes, codebook_loss, commitment_loss


class LatentActionGenerator(nn.Module):
    """LAG of Appendix D.1: (s_t, s_{t+1}) -> z_e in R^D."""

    def __init__(self, config: FICCConfig):
        super().__init__()
        c, s, m = config.channels, config.state_size, config.bn_momentum
        self.mode = config.lag_input
        if self.mode == "concat":
            self.conv_in = conv3x3(2 * c, c)
        else:
            self.conv_in = conv3x3(c, c)
            self.conv_next = conv3x3(c, c)
        self.bn_in = nn.BatchNorm2d(c, momentum=m)
        self.block = ResidualBlock(c, bn_momentum=m)
        self.conv_out = conv3x3(c, config.lag_planes)
        self.bn_out = nn.BatchNorm2d(config.lag_planes, momentum=m)
        self.fc = nn.Linear(config.lag_planes * s * s, config.code_dim)
        self.norm = (
            nn.BatchNorm1d(config.code_dim, affine=False, momentum=m) if config.lag_output_norm else None
        )

    def forward(self, state: Tensor, next_state: Tensor) -> Tensor:
        if self.mode == "concat":
            x = self.conv_in(torch.cat([state, next_state], dim=1))
        else:
            x = self.conv_in(state) + self.conv_next(next_state)
        x = self.block(F.relu(self.bn_in(x)))
        x = F.relu(self.bn_out(self.conv_out(x)))
        z = self.fc(x.flatten(1))
        return self.norm(z) if self.norm is not None else z


def _bce_minus_entropy(logits: Tensor, target: Tensor) -> Tensor:
    """Per-sample BCE summed over pixels, minus the target's own entropy (0 for a perfect prediction)."""
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    entropy = -(torch.special.xlogy(target, target) + torch.special.xlogy(1 - target, 1 - target))
    return (bce - entropy).flatten(1).sum(-1)


class FICCModel(nn.Module):
    """A FICC world model (``torch.nn.Module``); see the module docstring for the objective.

    Observations are ``(B, C * stack, H, W)`` tensors, uint8 in [0, 255] or float in [0, 1]; states are
    ``(B, channels, S, S)``. Device and dtype follow the module: ``model.to("cuda")`` just works.
    """

    def __init__(self, config: FICCConfig):
        super().__init__()
        self.config = config
        c, s, m = config.channels, config.state_size, config.bn_momentum
        frame_ch = config.obs.frame_channels
        self.representation = Representation(
            config.obs.channels, c, config.stem_channels, config.repr_blocks, m
        )
        self.dynamics = Dynamics(c, config.code_dim, config.dyn_blocks, m)
        self.lag = LatentActionGenerator(config)
        self.vq = VectorQuantizer(config.num_codes, config.code_dim, dead_code_reset=config.dead_code_reset)
        size = config.obs.height
        self.obs_decoder = (
            Decoder(c, frame_ch, config.decoder_channels, s, size, m) if config.obs_weight > 0 else None
        )
        diff_out = 2 * frame_ch if config.diff_decoder == "multiscale" else frame_ch
        self.diff_decoder = (
            Decoder(
                c + config.code_dim,
                diff_out,
                config.decoder_channels,
                s,
                size,
                m,
                multiscale=config.diff_decoder == "multiscale",
            )
            if config.diff_weight > 0
            else None
        )
        if config.consistency == "simsiam":
            flat = c * s * s
            self.projection: nn.Module | None = MLP(
                [flat, config.proj_hidden, config.proj_hidden, config.proj_out], last_bn=True, bn_momentum=m
            )
            self.prediction_head: nn.Module | None = MLP(
                [config.proj_out, config.pred_hidden, config.proj_out], bn_momentum=m
            )
        else:
            self.projection = None
            self.prediction_head = None

    # -- public inference API ------------------------------------------------------------------
    def _as_input(self, obs: Tensor) -> Tensor:
        p = next(self.parameters())
        if obs.dtype == torch.uint8:
            return obs.to(device=p.device, dtype=p.dtype) / 255.0
        return obs.to(device=p.device, dtype=p.dtype)

    def encode(self, obs: Tensor) -> Tensor:
        """R(o): observations (B, C*stack, H, W) (or one unbatched observation) -> states."""
        single = obs.dim() == 3
        x = self._as_input(obs.unsqueeze(0) if single else obs)
        if x.shape[1:] != self.config.obs.shape:
            from .errors import EnvError

            raise EnvError(
                f"observation shape {tuple(x.shape[1:])} does not match the model's {self.config.obs.shape} "
                "(C*stack, H, W); preprocess with ficc_zoo.make_env or the model's ObsConfig"
            )
        state = self.representation(x)
        return state[0] if single else state

    def action_planes(self, embedding: Tensor) -> Tensor:
        """Broadcast (B, D) latent-action embeddings to the (B, D, S, S) planes D consumes."""
        s = self.config.state_size
        return embedding[:, :, None, None].expand(-1, -1, s, s)

    def infer_latent_action(self, state: Tensor, next_state: Tensor) -> LatentAction:
        """LAG(s_t, s_{t+1}): code index, latent action fed to D, and pre-quantisation z_e."""
        z_e = self.lag(state, next_state)
        if self.config.quantize:
            # The exact codebook vector e_k (the objective uses the straight-through z_e + sg[e - z_e]).
            codes = self.vq.nearest(z_e)
            return LatentAction(code=codes, embedding=self.vq.codebook(codes), pre_quant=z_e)
        return LatentAction(code=self.vq.nearest(z_e), embedding=z_e, pre_quant=z_e)

    def predict(self, state: Tensor, latent_embedding: Tensor) -> Tensor:
        """D(s, z): the next latent state for a (B, D) latent action embedding."""
        return self.dynamics(state, self.action_planes(latent_embedding))

    def embedding(self, code_index: Tensor | int) -> Tensor:
        """Codebook embedding(s) e_k for code index(es) k."""
        idx = torch.as_tensor(code_index, device=self.vq.codebook.weight.device, dtype=torch.long)
        return self.vq.codebook(idx)

    def _crop(self, x: Tensor) -> Tensor:
        h = self.config.obs.height
        return x[..., :h, :h]

    def decode_observation(self, state: Tensor) -> Tensor:
        """Reconstruct the last frame of the stack, (B, C, H, W) in [0, 1]."""
        if self.obs_decoder is None:
            raise RuntimeError("this model was trained without observation reconstruction (obs_weight=0)")
        return torch.sigmoid(self._crop(self.obs_decoder(state)[-1]))

    def decode_difference(self, state: Tensor, latent: Tensor) -> Tensor:
        """Predict o_{t+1} - o_t of the last frame, (B, C, H, W) in [-1, 1], from s_t and a (B, D) latent."""
        if self.diff_decoder is None:
            raise RuntimeError("this model was trained without difference reconstruction (diff_weight=0)")
        out = self._crop(self.diff_decoder(torch.cat([state, self.action_planes(latent)], 1))[-1])
        if self.config.diff_decoder == "multiscale":
            bright, dark = torch.sigmoid(out).chunk(2, dim=1)
            return bright - dark
        return torch.tanh(out)

    # -- objective -------------------------------------------------------------------------------
    def observations(self, frames: Tensor) -> Tensor:
        """Stack a window of frames (B, T + stack, C, H, W) into observations (B, T + 1, C*stack, H, W)."""
        k = self.config.obs.frame_stack
        b, n, c, h, w = frames.shape
        steps = n - k + 1
        idx = torch.arange(steps, device=frames.device)[:, None] + torch.arange(k, device=frames.device)
        return frames[:, idx].reshape(b, steps, k * c, h, w)

    def _consistency(self, pred: Tensor, target: Tensor) -> Tensor:
        pred, target = pred.flatten(1), target.detach().flatten(1)
        if self.projection is not None and self.prediction_head is not None:
            pred = self.prediction_head(self.projection(pred))
            # SimSiam target branch: projection of the encoded state, no gradient.
            target = self.projection(target).detach()
        return -F.cosine_similarity(pred, target, dim=-1)

    def loss(self, frames: Tensor, augment: Callable[[Tensor, int], Tensor] | None = None) -> FICCLoss:
        """The FICC objective on a batch of windows.

        ``frames``: (B, T + stack, C, H, W), uint8 or float in [0, 1] (T = ``config.unroll_steps``).
        ``augment``: optional ``augment(images, window)`` over the encoder inputs (B * (T + 1), C*stack, H, W),
        ``window`` = T + 1 consecutive images per window; decoder targets stay clean.
        """
        cfg = self.config
        t_len = cfg.unroll_steps
        k = cfg.obs.frame_stack
        if frames.dim() != 5 or frames.shape[1] != t_len + k:
            raise ValueError(f"expected frames (B, {t_len + k}, C, H, W), got {tuple(frames.shape)}")
        x = self._as_input(frames)
        b = x.shape[0]
        obs = self.observations(x)
        enc_in = obs.flatten(0, 1)
        if augment is not None:
            enc_in = augment(enc_in, t_len + 1)
        states = self.representation(enc_in).unflatten(0, (b, t_len + 1))

        z_e = self.lag(states[:, :-1].flatten(0, 1), states[:, 1:].flatten(0, 1))
        if cfg.quantize:
            z, codes, codebook_loss, commitment_loss = self.vq(z_e)
        else:
            z, codes = z_e, self.vq.nearest(z_e.detach())
            codebook_loss = commitment_loss = z_e.new_zeros(())
        z = z.unflatten(0, (b, t_len))

        s_hat = [states[:, 0]]
        for t in range(t_len):
            s_hat.append(self.predict(s_hat[t], z[:, t]))
        pred_states = torch.stack(s_hat[1:], 1)

        zero = x.new_zeros(())
        consistency = self._consistency(pred_states.flatten(0, 1), states[:, 1:].flatten(0, 1))
        consistency = consistency.view(b, t_len).mean(0).sum()

        # Decoders run once over all unroll steps (batched) on s_hat_0..s_hat_{T-1}.
        src = torch.stack(s_hat[:-1], 1).flatten(0, 1)
        last = x[:, k - 1 :]  # last frame of each observation o_0..o_T: (B, T + 1, C, H, W)
        obs_loss = zero
        if self.obs_decoder is not None:
            logits = self._crop(self.obs_decoder(src)[-1])
            obs_loss = _bce_minus_entropy(logits, last[:, :-1].flatten(0, 1)).mean() * t_len
        diff_loss = zero
        if self.diff_decoder is not None:
            d_in = torch.cat([src, self.action_planes(z.flatten(0, 1))], 1)
            delta = (last[:, 1:] - last[:, :-1]).flatten(0, 1)
            if cfg.diff_decoder == "multiscale":
                diff_loss = self._multiscale_diff_loss(d_in, delta) * t_len
            else:
                pred = torch.tanh(self._crop(self.diff_decoder(d_in)[-1]))
                diff_loss = 0.5 * (pred - delta).pow(2).flatten(1).sum(-1).mean() * t_len

        state_l1 = zero
        if cfg.state_l1 > 0:
            state_l1 = cfg.state_l1 * (states[:, 0].abs().mean() + pred_states.abs().mean() * t_len)

        vq = (codebook_loss + cfg.commitment * commitment_loss) * t_len
        unroll_norm = 1.0 / t_len if cfg.average_over_unroll else 1.0
        consistency = cfg.consistency_weight * consistency * unroll_norm
        obs_loss = cfg.obs_weight * obs_loss * unroll_norm
        diff_loss = cfg.diff_weight * diff_loss * unroll_norm
        state_l1 = state_l1 * unroll_norm
        vq = cfg.vq_weight * vq
        total = consistency + obs_loss + diff_loss + vq + state_l1
        return FICCLoss(
            total=total,
            consistency=consistency,
            obs=obs_loss,
            diff=diff_loss,
            vq=vq,
            codebook=codebook_loss.detach(),
            commitment=commitment_loss.detach(),
            state_l1=state_l1,
            perplexity=perplexity(codes, cfg.num_codes),
            codes=codes.view(b, t_len).detach(),
        )

    def _multiscale_diff_loss(self, d_in: Tensor, delta: Tensor) -> Tensor:
        """Released-code difference loss: brightened / darkened maps, BCE at every decoder scale."""
        assert self.diff_decoder is not None
        outs = self.diff_decoder(d_in)
        full = outs[-1].shape[-1]
        target = torch.cat([delta.clamp(0, 1), (-delta).clamp(0, 1)], 1)
        pad = full - target.shape[-1]
        target = F.pad(target, (0, pad, 0, pad))
        total = d_in.new_zeros(())
        for logits in reversed(outs):
            while target.shape[-1] > logits.shape[-1]:
                target = F.max_pool2d(target, 2)
            total = total + _bce_minus_entropy(logits, target).mean()
        return total

    def forward(self, frames: Tensor) -> Tensor:
        """The total loss (so DDP and ``torch.compile`` wrap one call)."""
        return self.loss(frames).total

    # -- checkpoints -----------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path, **extras: Any) -> Path:
        """Write ``config.json`` + ``model.safetensors`` (+ extras) atomically; see :mod:`ficc_zoo.checkpoint`."""
        from .checkpoint import save_checkpoint

        return save_checkpoint(self, directory, **extras)

    @classmethod
    def from_pretrained(cls, directory: str | Path, device: str | torch.device = "cpu") -> FICCModel:
        """Load a checkpoint directory written by :meth:`save_pretrained` (never unpickles)."""
        from .checkpoint import load_checkpoint

        return load_checkpoint(directory, device=device)


def perplexity(codes: Tensor, num_codes: int) -> Tensor:
    """exp(entropy) of the code usage in a batch: 1 for a collapsed codebook, K for uniform use."""
    counts = torch.bincount(codes.flatten(), minlength=num_codes).float()
    p = counts / counts.sum().clamp_min(1)
    return torch.exp(-torch.special.xlogy(p, p).sum()).detach()


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = ["FICCLoss", "FICCModel", "LatentAction", "VectorQuantizer", "count_parameters", "perplexity"]
