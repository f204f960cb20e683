"""``ficc visualize``: PNG figures of what a pretrained FICC model learned.

- :func:`rollout_figure`: the paper's Figure 5, ground-truth frames above the frames decoded from the
  T-step unroll of D driven by the LAG's inferred codes (as in pretraining);
- :func:`latent_effects_figure`: Figure 6, for a few observations the next frame predicted under each code;
- :func:`counting_table_figure`: the adapter's counting table (actions x codes) with the chosen map M;
- :func:`training_curves_figure`: the loss terms of a run directory's ``metrics.jsonl``.

matplotlib is an optional extra (``pip install 'ficc-zoo[viz]'``); it is imported only here, with the
non-interactive Agg backend, so figures render on headless machines.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import DataError, FICCError
from .io import atomic_write_bytes

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from .evaluate import LabelledStore, Transitions
    from .model import FICCModel

ROLLOUT_NAME = "rollout.png"
EFFECTS_NAME = "latent_effects.png"
COUNTS_NAME = "counting_table.png"
CURVES_NAME = "training_curves.png"


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise FICCError("figures need matplotlib; install it with `pip install 'ficc-zoo[viz]'`") from None
    return plt


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Render a figure to PNG and write it atomically."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    _pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def _show(ax: Any, frame: np.ndarray, title: str | None = None) -> None:
    """Draw a (C, H, W) frame in [0, 1]."""
    img = np.clip(frame.transpose(1, 2, 0), 0.0, 1.0)
    if img.shape[-1] == 1:
        ax.imshow(img[..., 0], cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
    else:
        ax.imshow(img, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=8)


# -- choosing what to show ------------------------------------------------------------------------


def pick_rollouts(
    store: LabelledStore, trans: Transitions, horizon: int, count: int, seed: int = 0
) -> np.ndarray:
    """Positions in ``trans`` that start ``horizon`` consecutive transitions with the most pixel change.

    Random windows in Atari are often static; showing the busiest of a random sample makes the figure
    say something about the dynamics.
    """
    from .evaluate import _unroll_starts, last_frames

    cands = _unroll_starts(trans, 0, horizon, max(8 * count, 32), seed)
    if cands.size == 0:
        raise DataError(
            f"no episode holds {horizon + 1} consecutive frames; record longer episodes to visualize"
        )
    first = last_frames(store, trans.frame[cands])
    last = last_frames(store, trans.frame[cands + horizon - 1] + 1)
    change = np.abs(last - first).reshape(len(cands), -1).mean(1)
    best = cands[np.argsort(-change, kind="stable")[:count]]
    return np.sort(best)


# -- figures --------------------------------------------------------------------------------------


@dataclass
class Rollout:
    """Ground truth o_t .. o_{t+T} and the decoded unroll (C, H, W) frames in [0, 1]."""

    truth: np.ndarray
    predicted: np.ndarray
    codes: np.ndarray


def unroll(model: FICCModel, store: LabelledStore, trans: Transitions, start: int, horizon: int) -> Rollout:
    """Decode s_hat_0 .. s_hat_T, where s_hat_0 = R(o_t) and s_hat_{k+1} = D(s_hat_k, LAG(s_k, s_{k+1}))."""
    import torch

    from .evaluate import encode_frames, last_frames

    if model.obs_decoder is None:
        raise FICCError("the model has no observation decoder (obs_weight=0), so its unroll cannot be drawn")
    frames_idx = np.append(trans.frame[start : start + horizon], trans.frame[start + horizon - 1] + 1)
    with torch.inference_mode():
        states = encode_frames(model, store, frames_idx, len(frames_idx))
        la = model.infer_latent_action(states[:-1], states[1:])
        s_hat = states[:1]
        out = [model.decode_observation(s_hat)]
        for k in range(horizon):
            s_hat = model.predict(s_hat, la.embedding[k : k + 1])
            out.append(model.decode_observation(s_hat))
    pred = torch.cat(out).float().cpu().numpy()
    return Rollout(last_frames(store, frames_idx), pred, la.code.cpu().numpy())


def rollout_figure(rollouts: list[Rollout]) -> Figure:
    """Figure 5: per rollout, ground truth (top) and the decoded unroll (bottom)."""
    plt = _pyplot()
    cols = rollouts[0].truth.shape[0]
    fig, axes = plt.subplots(
        2 * len(rollouts), cols, figsize=(1.3 * cols, 2.7 * len(rollouts)), squeeze=False
    )
    for r, ro in enumerate(rollouts):
        for k in range(cols):
            _show(axes[2 * r, k], ro.truth[k], f"t+{k}" if r == 0 else None)
            code = f"code {ro.codes[k - 1]}" if k > 0 else "R(o_t)"
            _show(axes[2 * r + 1, k], ro.predicted[k], code)
        axes[2 * r, 0].set_ylabel("truth", fontsize=8)
        axes[2 * r + 1, 0].set_ylabel("unroll", fontsize=8)
    fig.suptitle("Dynamics unroll: ground truth vs decoded D(s, LAG code)", fontsize=10)
    return fig


def latent_effects(
    model: FICCModel, store: LabelledStore, frame_idx: np.ndarray, codes: list[int]
) -> np.ndarray:
    """Predicted next frames (N, len(codes), C, H, W) in [0, 1] under each code, from o_t at ``frame_idx``.

    With an observation decoder the frame is decode(D(s_t, e_k)); without one, o_t + the difference
    decoder's prediction.
    """
    import torch

    from .evaluate import encode_frames, last_frames

    with torch.inference_mode():
        states = encode_frames(model, store, frame_idx, len(frame_idx))
        out = []
        for k in codes:
            e = model.embedding(torch.full((len(frame_idx),), k, dtype=torch.long))
            if model.obs_decoder is not None:
                out.append(model.decode_observation(model.predict(states, e)).float().cpu().numpy())
            elif model.diff_decoder is not None:
                base = last_frames(store, frame_idx)
                out.append(np.clip(base + model.decode_difference(states, e).float().cpu().numpy(), 0.0, 1.0))
            else:
                raise FICCError("the model has neither decoder, so latent-action effects cannot be drawn")
    return np.stack(out, axis=1)


def latent_effects_figure(
    truth: np.ndarray,
    truth_next: np.ndarray,
    effects: np.ndarray,
    codes: list[int],
    usage: np.ndarray | None = None,
) -> Figure:
    """Figure 6: per row o_t, o_{t+1}, then the next frame predicted under each code."""
    plt = _pyplot()
    rows, cols = effects.shape[0], effects.shape[1] + 2
    fig, axes = plt.subplots(rows, cols, figsize=(1.2 * cols, 1.35 * rows), squeeze=False)
    for r in range(rows):
        _show(axes[r, 0], truth[r], "o_t" if r == 0 else None)
        _show(axes[r, 1], truth_next[r], "o_t+1" if r == 0 else None)
        for j, k in enumerate(codes):
            title = None
            if r == 0:
                title = f"z={k}" if usage is None else f"z={k} ({100 * usage[k]:.0f}%)"
            _show(axes[r, j + 2], effects[r, j], title)
    fig.suptitle("Latent-action effects: next frame predicted under each code (use in %)", fontsize=10)
    return fig


def counting_table_figure(
    counts: np.ndarray, mapping: dict[int, int], action_names: list[str] | None = None
) -> Figure:
    """Heatmap of P(code | action) from the adapter's counting table, with M(a) boxed."""
    plt = _pyplot()
    from matplotlib.patches import Rectangle

    counts = np.asarray(counts, dtype=np.float64)
    n_a, n_k = counts.shape
    rows = counts.sum(1, keepdims=True)
    probs = np.divide(counts, rows, out=np.zeros_like(counts), where=rows > 0)
    fig, ax = plt.subplots(figsize=(max(4.0, 0.38 * n_k + 2.0), max(2.5, 0.38 * n_a + 1.2)))
    im = ax.imshow(probs, cmap="viridis", vmin=0.0, vmax=1.0, aspect="auto")
    for a, k in mapping.items():
        ax.add_patch(Rectangle((k - 0.5, a - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=2))
    labels = action_names if action_names and len(action_names) == n_a else [str(a) for a in range(n_a)]
    ax.set_yticks(range(n_a), [f"{lab} ({int(rows[i, 0])})" for i, lab in enumerate(labels)], fontsize=7)
    ax.set_xticks(range(n_k), [str(k) for k in range(n_k)], fontsize=7)
    ax.set_xlabel("latent code k")
    ax.set_ylabel("true action a (transitions)")
    ax.set_title("Adapter counting table P(code | action); red: chosen map M(a)", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.04)
    return fig


def read_metrics_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """Records of a run's ``metrics.jsonl``; a truncated last line (a run killed mid-write) is skipped."""
    records = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("step"), (int, float)):
            records.append(rec)
    return records


def _series(records: list[dict[str, Any]]) -> dict[str, dict[str, list[tuple[float, float]]]]:
    """{panel: {line: [(step, value)]}}: ``train/total`` and ``val/total`` share the panel ``total``."""
    panels: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for rec in records:
        if "event" in rec:  # start / stop markers carry counts, not curves
            continue
        for key, value in rec.items():
            if key == "step" or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if not math.isfinite(value):
                continue
            line, _, panel = key.rpartition("/")
            panels.setdefault(panel, {}).setdefault(line or panel, []).append(
                (float(rec["step"]), float(value))
            )
    # A term that is zero throughout (a disabled loss) is an empty panel, not a curve.
    return {
        name: lines
        for name, lines in panels.items()
        if any(v != 0.0 for pts in lines.values() for _, v in pts)
    }


def training_curves_figure(records: list[dict[str, Any]]) -> Figure:
    """One panel per logged quantity against ``step``; train / val series of a quantity share a panel."""
    plt = _pyplot()
    panels = _series(records)
    if not panels:
        raise DataError("metrics.jsonl has no numeric series besides 'step'; nothing to plot")
    names = sorted(panels)
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 2.6 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        values_all: list[float] = []
        for line, pts in sorted(panels[name].items()):
            steps, values = zip(*pts)
            values_all += values
            ax.plot(steps, values, marker="." if len(pts) < 50 else None, linewidth=1.2, label=line)
        if min(values_all) > 0 and max(values_all) / min(values_all) > 30:
            ax.set_yscale("log")
        if len(panels[name]) > 1:
            ax.legend(fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    fig.suptitle("Training curves (metrics.jsonl)", fontsize=10)
    fig.tight_layout()
    return fig


# -- the command ----------------------------------------------------------------------------------


def visualize(
    model: FICCModel,
    data: str | Path | LabelledStore,
    out_dir: str | Path,
    *,
    run_dir: str | Path | None = None,
    rollouts: int = 3,
    observations: int = 4,
    max_codes: int = 12,
    max_transitions: int = 5000,
    seed: int = 0,
) -> dict[str, Path]:
    """Write every figure the data allows into ``out_dir``; returns {figure name: path}.

    The counting table needs action labels, the training curves a run directory with ``metrics.jsonl``;
    both are skipped (not an error) when absent.
    """
    from .adapter import ActionAdapter
    from .evaluate import _num_actions, infer_transitions, labelled_transitions, last_frames, open_labelled
    from .metrics import code_usage

    _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store, data_dir = open_labelled(data, model.config.obs)
    model.eval()
    labelled = store.labels is not None and "actions" in store.labels
    trans = labelled_transitions(store, max_transitions, require_labels=labelled)
    horizon = model.config.unroll_steps
    written: dict[str, Path] = {}

    if model.obs_decoder is not None:
        starts = pick_rollouts(store, trans, horizon, rollouts, seed)
        fig = rollout_figure([unroll(model, store, trans, int(p), horizon) for p in starts])
        written["rollout"] = save_figure(fig, out / ROLLOUT_NAME)

    inf = infer_transitions(model, store, trans, 256)
    k_codes = model.config.num_codes
    usage = code_usage(inf.codes, k_codes)
    # The most used codes first: unused ones were never trained to mean anything to D.
    shown = sorted(np.argsort(-usage, kind="stable")[: min(max_codes, k_codes)].tolist())
    picks = pick_rollouts(store, trans, 1, observations, seed + 1)
    frame_idx = trans.frame[picks]
    effects = latent_effects(model, store, frame_idx, shown)
    fig = latent_effects_figure(
        last_frames(store, frame_idx), last_frames(store, frame_idx + 1), effects, shown, usage
    )
    written["latent_effects"] = save_figure(fig, out / EFFECTS_NAME)

    if labelled:
        from .evaluate import read_identifiability

        num_actions = _num_actions(
            store, read_identifiability(data_dir, getattr(store, "path", None)), trans.action
        )
        adapter = ActionAdapter(num_actions, k_codes, allow_sharing=num_actions > k_codes)
        adapter.update(trans.action, inf.codes)
        mapping = adapter.build()
        names = _action_names(store)
        written["counting_table"] = save_figure(
            counting_table_figure(adapter.counts, mapping, names), out / COUNTS_NAME
        )

    if run_dir is not None:
        jsonl = Path(run_dir) / "metrics.jsonl"
        if not jsonl.is_file():
            raise DataError(f"{jsonl} does not exist; pass the directory `ficc pretrain --out` wrote")
        records = read_metrics_jsonl(jsonl)
        if not records:
            raise DataError(f"{jsonl} holds no records with a 'step'; the run logged nothing yet")
        written["training_curves"] = save_figure(training_curves_figure(records), out / CURVES_NAME)
    return written


def _action_names(store: LabelledStore) -> list[str] | None:
    meta = store.meta if isinstance(store.meta, dict) else {}
    for source in (meta.get("collect", {}), meta):
        names = source.get("action_meanings") if isinstance(source, dict) else None
        if isinstance(names, list) and all(isinstance(n, str) for n in names):
            return names
    return None


__all__ = [
    "COUNTS_NAME",
    "CURVES_NAME",
    "EFFECTS_NAME",
    "ROLLOUT_NAME",
    "Rollout",
    "counting_table_figure",
    "latent_effects",
    "latent_effects_figure",
    "pick_rollouts",
    "read_metrics_jsonl",
    "rollout_figure",
    "save_figure",
    "training_curves_figure",
    "unroll",
    "visualize",
]
