"""Learning curves and a results table for groups of ``ficc finetune`` runs (e.g. scratch vs FICC).

    python scripts/compare_runs.py --group scratch runs/scratch_s0 runs/scratch_s1 runs/scratch_s2 \\
        --group FICC runs/ficc_s0 runs/ficc_s1 runs/ficc_s2 --out docs/figures/atari_breakout.png

Left: evaluation return (argmax of visits, test protocol) at each evaluation, one line per seed.
Right: training-episode return (self-play, with exploration) as a running mean over 20 episodes.
Prints a markdown table of the evaluations and the final scores (mean +- std over seeds, HNS).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _records(run: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--group", nargs="+", action="append", required=True, metavar=("NAME", "RUN"))
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--title", default=None)
    args = p.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_eval, ax_train) = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    rows = []
    for gi, (name, *runs) in enumerate(args.group):
        finals, hns = [], []
        for ri, run_str in enumerate(runs):
            run = Path(run_str)
            records = _records(run)
            if (run / "results.json").is_file():
                res = json.loads((run / "results.json").read_text())
                evals = res["evaluations"]
            else:  # still running (or stopped): its evaluations so far, from the log
                evals = [
                    {"env_step": r["step"], "mean_return": r["eval/mean_return"], "hns": r.get("eval/hns")}
                    for r in records
                    if "eval/mean_return" in r
                ]
                seed = json.loads((run / "run.json").read_text())["seed"]
                steps = max((int(r.get("learner_step", 0)) for r in records), default=0)
                res = {
                    "evaluations": evals,
                    "final": evals[-1],
                    "seed": f"{seed} (running)",
                    "learner_steps": steps,
                }
            label = name if ri == 0 else None
            ax_eval.plot(
                [e["env_step"] for e in evals],
                [e["mean_return"] for e in evals],
                "o-",
                color=colors[gi],
                label=label,
            )
            sp = [(r["step"], r["selfplay/return"]) for r in records if "selfplay/return" in r]
            if sp:
                steps, rets = np.array(sp).T
                k = min(20, len(rets))
                smooth = np.convolve(rets, np.ones(k) / k, mode="valid")
                ax_train.plot(steps[k - 1 :], smooth, color=colors[gi], alpha=0.8, label=label)
            finals.append(res["final"]["mean_return"])
            hns.append(res["final"]["hns"] if res["final"]["hns"] is not None else float("nan"))
            cells = " | ".join(f"{e['mean_return']:.2f}" for e in evals)
            rows.append(f"| {name} | {res['seed']} | {cells} | {res['learner_steps']} |")
        known = [h for h in hns if not np.isnan(h)]
        hns_text = f"; HNS {np.mean(known):.4f}" if known else ""
        print(
            f"{name}: final {np.mean(finals):.2f} +- {np.std(finals):.2f} over {len(finals)} seeds "
            f"({', '.join(f'{v:.2f}' for v in finals)}){hns_text}"
        )
    print("\n".join(rows))
    for ax, ylabel in ((ax_eval, "evaluation return"), (ax_train, "training episode return (mean of 20)")):
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend()
    if args.title:
        fig.suptitle(args.title)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
