"""``ficc evaluate``: judge a pretrained FICC model on held-out labelled recordings, on a CPU, in minutes.

The true actions of a recording (``ficc collect --labels``) are used here only, never for pretraining.
For one recording (one game) :func:`evaluate` reports, as in ``shared/spec/evaluation.md``:

1. action recoverability: counting-table accuracy (code -> most frequent action, fitted on the first
   ``train_fraction`` of the transitions, scored on the rest), NMI(code; action) and a linear probe on the
   pre-quantisation LAG output, beside chance and the identifiability ceiling, and r = (acc - chance) /
   (ceiling - chance);
2. codebook health: perplexity, active codes, H(code | action), adapter purity, and whether it collapsed;
3. controllability: cos(proj(s_hat_{t+k}), proj(s_{t+k})) for k = 1..T unrolled with inferred codes,
   adapter codes of the true actions and random codes, their gap and the adapter transfer ratio;
4. changed pixels: F1 of the difference decoder's brightened / darkened maps and the PSNR of the observation
   decoder relative to copying the last observed frame, for k = 1..T.

Everything runs in batched forward passes under ``torch.inference_mode``; frames are read from a
:class:`~ficc_zoo.data.FrameStore` in recording order, respecting episodes and frame stacking.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from . import metrics as M
from .errors import CheckpointError, ConfigError, DataError
from .io import atomic_write_json, atomic_write_text

if TYPE_CHECKING:
    import torch

    from .adapter import ActionAdapter
    from .config import ObsConfig
    from .model import FICCModel

IDENTIFIABILITY_NAME = "identifiability.json"
#: Section of a checkpoint's metrics.json that holds ``ficc evaluate`` results, one entry per game.
METRICS_KEY = "evaluation"
CARD_BEGIN = "<!-- ficc-evaluate:begin -->"
CARD_END = "<!-- ficc-evaluate:end -->"


class LabelledStore(Protocol):
    """What evaluation needs of a :class:`ficc_zoo.data.FrameStore`."""

    @property
    def obs(self) -> ObsConfig: ...
    @property
    def episodes(self) -> Sequence[tuple[int, int]]: ...
    @property
    def labels(self) -> dict[str, np.ndarray] | None: ...
    @property
    def meta(self) -> dict[str, Any]: ...
    def frames(self, idx: Any) -> np.ndarray: ...


@dataclass(frozen=True)
class EvalConfig:
    """How much of a recording to use and how; the defaults run 20k transitions in minutes on CPU."""

    #: Labelled transitions read from the start of the recording (in order); 0 = all.
    max_transitions: int = 20_000
    #: Leading fraction of the transitions that fits the counting table, probe and adapter.
    train_fraction: float = 0.5
    #: Unroll starts (taken from the test split) for controllability and changed pixels.
    rollouts: int = 1000
    #: Unroll length; 0 = the model's ``unroll_steps``.
    horizon: int = 0
    #: Frames / transitions per forward pass.
    batch_size: int = 256
    #: |o_{t+1} - o_t| above this (on [0, 1] pixels) counts as a changed pixel.
    diff_threshold: float = 0.1
    seed: int = 0

    def validate(self) -> None:
        if not 0.0 < self.train_fraction < 1.0:
            raise ConfigError(f"train_fraction={self.train_fraction} must lie strictly between 0 and 1")
        if self.max_transitions < 0 or self.rollouts < 0 or self.horizon < 0:
            raise ConfigError("max_transitions, rollouts and horizon must be >= 0")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size={self.batch_size} must be >= 1")
        if not 0.0 < self.diff_threshold < 1.0:
            raise ConfigError(f"diff_threshold={self.diff_threshold} must lie in (0, 1)")


# -- sequential access to labelled transitions ---------------------------------------------------


@dataclass
class Transitions:
    """Labelled transitions frame[i] -> frame[i + 1] of a store, in recording order."""

    #: Global frame index i of o_t.
    frame: np.ndarray
    #: The true action taken at frame i.
    action: np.ndarray
    #: Index of the episode holding the transition.
    episode: np.ndarray

    def __len__(self) -> int:
        return int(self.frame.size)


def labelled_transitions(store: LabelledStore, limit: int = 0, require_labels: bool = True) -> Transitions:
    """Every transition inside an episode whose action is recorded, in order, the first ``limit`` of them.

    With ``require_labels=False`` an unlabelled store gives all in-episode transitions, with action -1.
    """
    labels = store.labels
    if labels is None or "actions" not in labels:
        if require_labels:
            raise DataError(
                "the recording has no action labels; record held-out data with "
                "`ficc collect ENV --labels --out DIR`"
            )
        total_frames = max((int(end) for _, end in store.episodes), default=0)
        actions = np.full(total_frames, -1, dtype=np.int64)
    else:
        actions = np.asarray(labels["actions"]).astype(np.int64)
    frames, acts, eps = [], [], []
    total = 0
    for e, (start, end) in enumerate(store.episodes):
        idx = np.arange(start, end - 1)
        if require_labels:
            idx = idx[actions[idx] >= 0]
        if limit:
            idx = idx[: max(limit - total, 0)]
        frames.append(idx)
        acts.append(actions[idx])
        eps.append(np.full(idx.size, e, dtype=np.int64))
        total += idx.size
        if limit and total >= limit:
            break
    if total == 0:
        raise DataError("the recording holds no labelled transitions; record longer episodes with --labels")
    return Transitions(np.concatenate(frames), np.concatenate(acts), np.concatenate(eps))


def _episode_starts(store: LabelledStore) -> tuple[np.ndarray, np.ndarray]:
    eps = np.asarray(store.episodes, dtype=np.int64).reshape(-1, 2)
    return eps[:, 0], eps[:, 1]


def stacked_observations(store: LabelledStore, frame_idx: np.ndarray, stack: int) -> np.ndarray:
    """Observations (N, C * stack, H, W) uint8 at global frames ``frame_idx``.

    The observation at frame i stacks frames i - stack + 1 .. i, repeating the episode's first frame
    before it (the stacking the sampler and the environment wrappers use).
    """
    k = stack
    starts, ends = _episode_starts(store)
    ep = np.searchsorted(starts, frame_idx, side="right") - 1
    if (ep < 0).any() or (frame_idx >= ends[ep]).any():
        raise DataError("frame index outside every episode of the store; the store's episode list is broken")
    offsets = np.arange(-(k - 1), 1)
    idx = np.maximum(frame_idx[:, None] + offsets, starts[ep][:, None])
    flat = store.frames(idx.reshape(-1))
    n, (h, w, c) = frame_idx.size, flat.shape[1:]
    return np.ascontiguousarray(flat.reshape(n, k, h, w, c).transpose(0, 1, 4, 2, 3)).reshape(n, k * c, h, w)


def last_frames(store: LabelledStore, frame_idx: np.ndarray) -> np.ndarray:
    """Frames (N, C, H, W) as float32 in [0, 1]: what the decoders reconstruct."""
    f = store.frames(np.asarray(frame_idx).reshape(-1))
    return np.ascontiguousarray(f.transpose(0, 3, 1, 2)).astype(np.float32) / 255.0


def _batches(n: int, size: int) -> Iterator[slice]:
    for i in range(0, n, size):
        yield slice(i, min(i + size, n))


# -- model forward passes -------------------------------------------------------------------------


def encode_frames(
    model: FICCModel, store: LabelledStore, frame_idx: np.ndarray, batch_size: int
) -> torch.Tensor:
    """R(o) at every frame of ``frame_idx``, batched: (N, C, S, S) on the model's device."""
    import torch

    out = []
    device = next(model.parameters()).device
    with torch.inference_mode():
        for sl in _batches(frame_idx.size, batch_size):
            obs = torch.from_numpy(stacked_observations(store, frame_idx[sl], model.config.obs.frame_stack))
            obs = obs.to(device)
            out.append(model.encode(obs))
    return torch.cat(out)


@dataclass
class Inference:
    """Encoded states of a transition set and what the LAG says about each transition."""

    #: R(o) of every distinct frame involved, (F, C, S, S) on the model's device.
    states: torch.Tensor
    #: Rows of ``states`` holding s_t and s_{t+1} of each transition.
    cur: torch.Tensor
    nxt: torch.Tensor
    codes: np.ndarray
    pre_quant: np.ndarray


def infer_transitions(
    model: FICCModel, store: LabelledStore, trans: Transitions, batch_size: int
) -> Inference:
    """Encode every frame that starts or ends a transition once, then run the LAG on each transition."""
    import torch

    frame_ids = np.unique(np.concatenate([trans.frame, trans.frame + 1]))
    states = encode_frames(model, store, frame_ids, batch_size)
    cur = torch.as_tensor(np.searchsorted(frame_ids, trans.frame), device=states.device)
    nxt = torch.as_tensor(np.searchsorted(frame_ids, trans.frame + 1), device=states.device)
    codes_l, pre_l = [], []
    with torch.inference_mode():
        for sl in _batches(len(trans), batch_size):
            la = model.infer_latent_action(states[cur[sl]], states[nxt[sl]])
            codes_l.append(la.code.cpu().numpy())
            pre_l.append(la.pre_quant.float().cpu().numpy())
    return Inference(states, cur, nxt, np.concatenate(codes_l).astype(np.int64), np.concatenate(pre_l))


def _projection(model: FICCModel, states: torch.Tensor) -> torch.Tensor:
    flat = states.flatten(1)
    return model.projection(flat) if model.projection is not None else flat


def _check_compatible(model: FICCModel, store: LabelledStore) -> None:
    mo = model.config.obs
    shape = tuple(store.frames(np.zeros(1, dtype=np.int64)).shape[1:])
    if shape != mo.frame_shape:
        raise DataError(
            f"the recording's frames are {shape} (H, W, C) but the model expects {mo.frame_shape}; "
            "open the data with the model's ObsConfig (ficc_zoo.data.open_dataset(path, model.config.obs))"
        )


# -- the evaluation -------------------------------------------------------------------------------


def read_identifiability(*dirs: Path | str | None) -> dict[str, Any] | None:
    """``identifiability.json`` from the first directory that has a valid one."""
    for d in dirs:
        if d is None:
            continue
        path = Path(d) / IDENTIFIABILITY_NAME
        if not path.is_file():
            continue
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise DataError(f"{path} is not valid JSON; re-record it with `ficc collect --labels`") from None
        if not isinstance(data, dict) or not isinstance(data.get("samples", []), list):
            raise DataError(
                f"{path} is not an identifiability record; re-record it with `ficc collect --labels`"
            )
        return data
    return None


def _num_actions(store: LabelledStore, ident: dict[str, Any] | None, actions: np.ndarray) -> int:
    candidates = [int(actions.max()) + 1]
    for source in (
        ident or {},
        store.meta,
        store.meta.get("collect", {}) if isinstance(store.meta, dict) else {},
    ):
        value = source.get("num_actions") if isinstance(source, dict) else None
        if isinstance(value, int) and value > 0:
            candidates.append(value)
    return max(candidates)


def game_name(store: LabelledStore, data_dir: Path | str | None) -> str:
    """A short label for tables: the recorded env id if known, else the data directory's name."""
    meta = store.meta if isinstance(store.meta, dict) else {}
    for source in (meta, meta.get("collect", {}), meta.get("source", {})):
        if isinstance(source, dict):
            for key in ("env_id", "env", "game"):
                if isinstance(source.get(key), str) and source[key]:
                    return str(source[key])
    if data_dir is not None:
        return Path(data_dir).resolve().name
    return "data"


def _clean(value: Any) -> Any:
    """JSON-safe: NaN / inf become null, numpy scalars become Python numbers."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


@dataclass
class EvaluationResult:
    """The metrics (JSON-ready) plus the arrays the figures need."""

    metrics: dict[str, Any]
    adapter: ActionAdapter
    transitions: Transitions
    codes: np.ndarray


def evaluate(
    model: FICCModel,
    data: str | Path | LabelledStore,
    config: EvalConfig | None = None,
    *,
    progress: bool = False,
) -> dict[str, Any]:
    """Evaluate ``model`` on one labelled recording (a ``ficc collect --labels`` directory or a store).

    Returns a JSON-ready dict (NaN as None); see :func:`print_report` for a readable table.
    """
    return run_evaluation(model, data, config, progress=progress).metrics


def open_labelled(data: str | Path | LabelledStore, obs: ObsConfig) -> tuple[LabelledStore, Path | None]:
    """Open a data directory as a store preprocessed like the model's observations."""
    if not isinstance(data, (str, Path)):
        where = getattr(data, "path", None)
        return data, Path(where) if where is not None else None
    path = Path(data)
    if not path.exists():
        raise DataError(f"{path} does not exist; pass a directory recorded with `ficc collect ENV --labels`")
    from .data import open_dataset

    return open_dataset(path, obs), path


def run_evaluation(
    model: FICCModel,
    data: str | Path | LabelledStore,
    config: EvalConfig | None = None,
    *,
    progress: bool = False,
) -> EvaluationResult:
    """:func:`evaluate`, also returning the fitted adapter and the inferred codes (for figures)."""

    from .adapter import ActionAdapter

    cfg = config or EvalConfig()
    cfg.validate()
    t0 = time.perf_counter()
    store, data_dir = open_labelled(data, model.config.obs)
    _check_compatible(model, store)
    model.eval()
    mcfg = model.config
    horizon = cfg.horizon or mcfg.unroll_steps
    k_codes = mcfg.num_codes

    trans = labelled_transitions(store, cfg.max_transitions)
    n = len(trans)
    if n < 4:
        raise DataError(
            f"only {n} labelled transitions; record at least a few hundred for a meaningful score"
        )
    timings = {"open": time.perf_counter() - t0}
    _log(progress, f"{n} labelled transitions from {len(set(trans.episode.tolist()))} episode(s)")

    inf = infer_transitions(model, store, trans, cfg.batch_size)
    states, cur, nxt, codes, pre_quant = inf.states, inf.cur, inf.nxt, inf.codes, inf.pre_quant
    timings["encode_and_lag"] = time.perf_counter() - t0 - sum(timings.values())
    _log(progress, f"encoded {states.shape[0]} observations ({timings['encode_and_lag']:.1f} s)")

    ident = read_identifiability(data_dir, getattr(store, "path", None))
    num_actions = _num_actions(store, ident, trans.action)
    n_train = min(max(round(n * cfg.train_fraction), 1), n - 1)
    tr, te = slice(0, n_train), slice(n_train, n)
    a_tr, a_te, c_tr, c_te = trans.action[tr], trans.action[te], codes[tr], codes[te]

    # 1. action recoverability.
    policy = np.bincount(trans.action, minlength=num_actions) / n
    chance = float(policy.max())
    ceiling: float | None = None
    ceiling_states = 0
    if ident is not None and ident.get("samples"):
        groups = [s["groups"] for s in ident["samples"] if isinstance(s, dict) and "groups" in s]
        valid = [g for g in groups if all(0 <= a < num_actions for grp in g for a in grp)]
        if valid:
            ceiling = M.identifiability_ceiling(valid, policy)
            ceiling_states = len(valid)
    counting = M.counting_accuracy(c_tr, a_tr, c_te, a_te, k_codes, num_actions)
    probe = M.linear_probe_accuracy(pre_quant[tr], a_tr, pre_quant[te], a_te, num_actions)
    recover = {
        "counting_accuracy": counting,
        "linear_probe": probe,
        "nmi": M.nmi(c_te, a_te),
        "chance": chance,
        "uniform_chance": 1.0 / num_actions,
        "ceiling": ceiling,
        "ceiling_uniform": ident.get("ceiling") if ident else None,
        "ceiling_states": ceiling_states,
        "r_counting": M.ceiling_normalised(counting, chance, ceiling),
        "r_probe": M.ceiling_normalised(probe, chance, ceiling),
    }
    timings["recoverability"] = time.perf_counter() - t0 - sum(timings.values())
    _log(progress, f"counting accuracy {counting:.3f}, probe {probe:.3f} ({timings['recoverability']:.1f} s)")

    # 2. codebook health; the adapter is fitted on the train split like the counting table.
    adapter = ActionAdapter(num_actions, k_codes, allow_sharing=num_actions > k_codes)
    adapter.update(a_tr, c_tr)
    mapping = adapter.build()
    ppl = M.perplexity(c_te, k_codes)
    codebook = {
        "perplexity": ppl,
        "active_codes": M.active_codes(c_te, k_codes),
        "num_codes": k_codes,
        "h_code_given_action": M.conditional_entropy(c_te, a_te),
        "h_code": math.log(ppl),
        "adapter_purity": M.adapter_purity(c_te, a_te, mapping),
        # LAG-D (quantize=False) never trains its codebook: nearest codes say nothing about collapse.
        "quantized": mcfg.quantize,
        "collapsed": mcfg.quantize and M.is_collapsed(ppl),
        "mapping": {str(a): int(k) for a, k in mapping.items()},
    }

    # 3 + 4. unrolls from test-split starts whose next `horizon` transitions are all recorded.
    starts = _unroll_starts(trans, n_train, horizon, cfg.rollouts, cfg.seed)
    control, pixels = _unroll_metrics(
        model, store, trans, states, (cur, nxt), codes, pre_quant, adapter, starts, horizon, cfg
    )
    timings["unrolls"] = time.perf_counter() - t0 - sum(timings.values())
    _log(progress, f"{control['rollouts']} unrolls of {horizon} steps ({timings['unrolls']:.1f} s)")

    result = {
        "game": game_name(store, data_dir),
        "data": str(data_dir) if data_dir is not None else None,
        "transitions": n,
        "train_transitions": n_train,
        "test_transitions": n - n_train,
        "num_actions": num_actions,
        "recoverability": recover,
        "codebook": codebook,
        "controllability": control,
        "pixels": pixels,
        "settings": asdict(cfg) | {"horizon": horizon},
        "seconds": time.perf_counter() - t0,
        "timings": timings,
    }
    return EvaluationResult(_clean(result), adapter, trans, codes)


def _unroll_starts(trans: Transitions, first: int, horizon: int, limit: int, seed: int) -> np.ndarray:
    """Positions p >= first such that transitions p .. p + horizon - 1 are consecutive in one episode."""
    n = len(trans)
    if n - first < horizon or limit == 0:
        return np.zeros(0, dtype=np.int64)
    p = np.arange(first, n - horizon + 1)
    ok = (trans.frame[p + horizon - 1] - trans.frame[p] == horizon - 1) & (
        trans.episode[p + horizon - 1] == trans.episode[p]
    )
    p = p[ok]
    if p.size > limit:
        p = np.sort(np.random.default_rng(seed).choice(p, size=limit, replace=False))
    return p


def _unroll_metrics(
    model: FICCModel,
    store: LabelledStore,
    trans: Transitions,
    states: torch.Tensor,
    rows: tuple[torch.Tensor, torch.Tensor],
    codes: np.ndarray,
    pre_quant: np.ndarray,
    adapter: ActionAdapter,
    starts: np.ndarray,
    horizon: int,
    cfg: EvalConfig,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Cosines of unrolled vs encoded states under three code sequences, and the decoders' pixel scores."""
    import torch

    ks = list(range(1, horizon + 1))
    space = "projection" if model.projection is not None else "state"
    if starts.size == 0:
        return {"k": ks, "rollouts": 0, "space": space}, {"k": ks, "rollouts": 0}
    cur, nxt = rows
    device = states.device
    rng = np.random.default_rng(cfg.seed + 1)
    codebook = model.vq.codebook.weight
    has_obs, has_diff = model.obs_decoder is not None, model.diff_decoder is not None
    cos_sum = {name: np.zeros(horizon) for name in ("inferred", "adapter", "random")}
    counts = np.zeros((horizon, 2, 3), dtype=np.int64)
    sse_model, sse_copy, n_pix = np.zeros(horizon), np.zeros(horizon), np.zeros(horizon)

    def embed(code_idx: np.ndarray) -> torch.Tensor:
        return codebook[torch.as_tensor(code_idx, device=device)]

    with torch.inference_mode():
        for sl in _batches(starts.size, cfg.batch_size):
            steps = starts[sl][:, None] + np.arange(horizon)  # (B, horizon) positions in `trans`
            if model.config.quantize:
                inferred = [embed(codes[steps[:, j]]) for j in range(horizon)]
            else:  # LAG-D feeds z_e itself to D
                inferred = [torch.as_tensor(pre_quant[steps[:, j]], device=device) for j in range(horizon)]
            true_codes = adapter.codes_for(trans.action[steps])
            random_codes = rng.integers(0, model.config.num_codes, size=steps.shape)
            latents = {
                "inferred": inferred,
                "adapter": [embed(true_codes[:, j]) for j in range(horizon)],
                "random": [embed(random_codes[:, j]) for j in range(horizon)],
            }
            # Frames o_t .. o_{t+horizon} of each rollout: (horizon + 1, B, C, H, W).
            frame_idx = np.concatenate([trans.frame[steps], trans.frame[steps[:, -1:]] + 1], axis=1)
            flat = last_frames(store, frame_idx.T.reshape(-1))
            frames = flat.reshape(horizon + 1, len(steps), *flat.shape[1:])
            targets = [
                _projection(model, states[nxt[torch.as_tensor(steps[:, j], device=device)]])
                for j in range(horizon)
            ]
            for name, zs in latents.items():
                s_hat = states[cur[torch.as_tensor(steps[:, 0], device=device)]]
                for j in range(horizon):
                    if name == "inferred" and has_diff:
                        delta = model.decode_difference(s_hat, zs[j]).float().cpu().numpy()
                        counts[j] += M.change_counts(delta, frames[j + 1] - frames[j], cfg.diff_threshold)
                    s_hat = model.predict(s_hat, zs[j])
                    cos = torch.nn.functional.cosine_similarity(_projection(model, s_hat), targets[j], dim=-1)
                    cos_sum[name][j] += float(cos.double().sum())
                    if name == "inferred":
                        n_pix[j] += frames[j + 1].size
                        if has_obs:
                            recon = model.decode_observation(s_hat).float().cpu().numpy()
                            sse_model[j] += float(((recon - frames[j + 1]) ** 2).sum())
                            sse_copy[j] += float(((frames[0] - frames[j + 1]) ** 2).sum())
    n = float(starts.size)
    inferred_cos, adapter_cos, random_cos = (cos_sum[k] / n for k in ("inferred", "adapter", "random"))
    gap = inferred_cos - random_cos
    control = {
        "k": ks,
        "rollouts": int(starts.size),
        "space": space,
        "inferred": inferred_cos.tolist(),
        "adapter": adapter_cos.tolist(),
        "random": random_cos.tolist(),
        "gap": gap.tolist(),
        "gap_positive": bool((gap > 0).all()),
        "transfer": [M.transfer_ratio(a, b, c) for a, b, c in zip(inferred_cos, adapter_cos, random_cos)],
        "transfer_mean": M.transfer_ratio(
            float(inferred_cos.mean()), float(adapter_cos.mean()), float(random_cos.mean())
        ),
    }
    pixels: dict[str, Any] = {"k": ks, "rollouts": int(starts.size), "threshold": cfg.diff_threshold}
    pixels["changed_fraction"] = [float(counts[j, :, 2].sum()) / n_pix[j] for j in range(horizon)]
    if has_diff:
        f1 = [M.f1_from_counts(counts[j]) for j in range(horizon)]
        pixels |= {
            "f1_changed": [f["changed"] for f in f1],
            "f1_brightened": [f["brightened"] for f in f1],
            "f1_darkened": [f["darkened"] for f in f1],
        }
    if has_obs:
        psnr_m = [M.psnr_from_mse(sse_model[j] / n_pix[j]) for j in range(horizon)]
        psnr_c = [M.psnr_from_mse(sse_copy[j] / n_pix[j]) for j in range(horizon)]
        pixels |= {"psnr": psnr_m, "psnr_copy": psnr_c, "psnr_gain": [a - b for a, b in zip(psnr_m, psnr_c)]}
    return control, pixels


# -- models, run directories and where results go -------------------------------------------------


@dataclass
class ResolvedModel:
    """A loaded model and, when it came from a directory, where its checkpoint and run live."""

    model: FICCModel
    checkpoint_dir: Path | None
    run_dir: Path | None


_PREFERRED_CHECKPOINTS = ("final", "best", "last", "latest")


def find_checkpoint(path: Path) -> Path | None:
    """The checkpoint inside ``path``: itself, or in a run directory final/ (else best/, else the newest)."""
    from .checkpoint import CONFIG_NAME, WEIGHTS_NAME

    if (path / CONFIG_NAME).is_file():
        return path
    found = sorted(
        {c.parent for c in path.glob(f"**/{CONFIG_NAME}") if (c.parent / WEIGHTS_NAME).is_file()},
        key=lambda d: (len(d.relative_to(path).parts), str(d)),
    )
    if not found:
        return None
    for name in _PREFERRED_CHECKPOINTS:
        for d in found:
            if d.name == name:
                return d
    return max(found, key=lambda d: (d / WEIGHTS_NAME).stat().st_mtime)


def resolve_model(spec: str | Path, device: str = "cpu") -> ResolvedModel:
    """Load MODEL given as a checkpoint directory, a run directory, or a zoo name (:func:`ficc_zoo.load`)."""
    from .model import FICCModel

    path = Path(spec)
    if path.is_dir():
        ckpt = find_checkpoint(path)
        if ckpt is None:
            raise CheckpointError(
                f"{path} holds no checkpoint (config.json + model.safetensors); "
                "pass a checkpoint or run directory"
            )
        run_dir = (
            path if ckpt != path else (path.parent if (path.parent / "metrics.jsonl").is_file() else None)
        )
        return ResolvedModel(FICCModel.from_pretrained(ckpt, device=device), ckpt, run_dir)
    if path.exists():
        raise CheckpointError(
            f"{spec} is not a checkpoint directory; pass a directory written by `ficc pretrain`"
        )
    from .registry import load

    # A zoo model's files are pinned by sha256, so its metrics.json is never rewritten (checkpoint_dir None).
    return ResolvedModel(load(str(spec), device=device), None, None)


def merge_metrics(checkpoint_dir: Path, results: Sequence[dict[str, Any]]) -> Path:
    """Merge results into ``metrics.json`` under ``evaluation.<game>``, keeping every other key."""
    from .checkpoint import METRICS_NAME, read_json_file

    current = read_json_file(checkpoint_dir, METRICS_NAME) or {}
    section = current.get(METRICS_KEY)
    section = dict(section) if isinstance(section, dict) else {}
    for r in results:
        section[r["game"]] = r
    current[METRICS_KEY] = section
    path = checkpoint_dir / METRICS_NAME
    atomic_write_json(path, _clean(current))
    return path


def update_card(checkpoint_dir: Path, results: Sequence[dict[str, Any]]) -> Path | None:
    """Replace the evaluation section of the model card (README.md), if the checkpoint has one."""
    from .checkpoint import CARD_NAME

    path = checkpoint_dir / CARD_NAME
    if not path.is_file():
        return None
    text = path.read_text()
    block = f"{CARD_BEGIN}\n## Evaluation (`ficc evaluate`)\n\n{markdown_table(results)}\n{CARD_END}"
    if CARD_BEGIN in text and CARD_END in text:
        head, rest = text.split(CARD_BEGIN, 1)
        tail = rest.split(CARD_END, 1)[1]
        text = head + block + tail
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    atomic_write_text(path, text)
    return path


# -- tables ---------------------------------------------------------------------------------------


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}f}" if math.isfinite(value) else "-"
    return str(value)


def _recoverability_rows(r: dict[str, Any]) -> list[list[str]]:
    rec = r["recoverability"]
    chance, ceiling = _fmt(rec["chance"]), _fmt(rec["ceiling"])
    return [
        [
            r["game"],
            "counting-table acc",
            _fmt(rec["counting_accuracy"]),
            chance,
            ceiling,
            _fmt(rec["r_counting"], 2),
        ],
        [
            r["game"],
            "linear probe (z_e) acc",
            _fmt(rec["linear_probe"]),
            chance,
            ceiling,
            _fmt(rec["r_probe"], 2),
        ],
        [r["game"], "NMI(code; action)", _fmt(rec["nmi"]), "0.000", "-", "-"],
    ]


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(header)]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += [
        "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
        for row in rows
    ]
    return "\n".join(out)


def format_report(results: Sequence[dict[str, Any]]) -> str:
    """The terminal report: recoverability per game (value, chance, ceiling, r), then the other sections."""
    parts = [
        "Action recoverability (test split; chance = most frequent action, ceiling = identifiability bound)",
        _table(
            ["game", "metric", "value", "chance", "ceiling", "r"],
            [x for r in results for x in _recoverability_rows(r)],
        ),
        "",
        "Codebook health",
        _table(
            ["game", "perplexity", "active codes", "H(code|action)", "adapter purity", "collapsed"],
            [
                [
                    r["game"],
                    _fmt(r["codebook"]["perplexity"], 2),
                    f"{r['codebook']['active_codes']}/{r['codebook']['num_codes']}",
                    _fmt(r["codebook"]["h_code_given_action"]),
                    _fmt(r["codebook"]["adapter_purity"]),
                    "COLLAPSED" if r["codebook"]["collapsed"] else "no",
                ]
                for r in results
            ],
        ),
    ]
    for r in results:
        c, p = r["controllability"], r["pixels"]
        if not c.get("rollouts"):
            parts += ["", f"{r['game']}: no unroll of {len(c['k'])} steps fits in the test split"]
            continue
        rows = [
            ["cos, inferred codes", *(_fmt(v) for v in c["inferred"])],
            ["cos, adapter codes", *(_fmt(v) for v in c["adapter"])],
            ["cos, random codes", *(_fmt(v) for v in c["random"])],
            ["gap (inferred - random)", *(_fmt(v) for v in c["gap"])],
            ["transfer (b - c)/(a - c)", *(_fmt(v, 2) for v in c["transfer"])],
        ]
        if "f1_changed" in p:
            rows.append(["changed-pixel F1", *(_fmt(v) for v in p["f1_changed"])])
        if "psnr_gain" in p:
            rows.append(["PSNR gain vs copy (dB)", *(_fmt(v, 2) for v in p["psnr_gain"])])
        rows.append(["changed pixels (%)", *(_fmt(100 * v, 2) for v in p["changed_fraction"])])
        verdict = "positive at every k" if c["gap_positive"] else "NOT positive at every k"
        parts += [
            "",
            f"{r['game']}: controllability over {c['rollouts']} unrolls ({c['space']} space; gap {verdict})",
            _table(["", *(f"k={k}" for k in c["k"])], rows),
        ]
    return "\n".join(parts)


def markdown_table(results: Sequence[dict[str, Any]]) -> str:
    """The recoverability and codebook summary as a Markdown table (for model cards and docs)."""
    lines = [
        "| game | counting acc | probe acc | NMI | chance | ceiling | r | perplexity | purity | transfer |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        rec, cb, c = r["recoverability"], r["codebook"], r["controllability"]
        cells = [
            r["game"],
            _fmt(rec["counting_accuracy"]),
            _fmt(rec["linear_probe"]),
            _fmt(rec["nmi"]),
            _fmt(rec["chance"]),
            _fmt(rec["ceiling"]),
            _fmt(rec["r_counting"], 2),
            _fmt(cb["perplexity"], 2),
            _fmt(cb["adapter_purity"]),
            _fmt(c.get("transfer_mean"), 2),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _log(enabled: bool, message: str) -> None:
    if enabled:
        import sys

        print(f"[evaluate] {message}", file=sys.stderr, flush=True)
