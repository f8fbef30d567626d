"""Estimation error with 3-sigma bounds, and closed-loop safety with the estimator on.

1. One ``filter`` run on ``configs/paper.toml`` with the EKF: the error of every
   estimated component with its 3-sigma band -> ``results/estimation/errors.png``,
   and the RMS errors (the flow under the paper's field, seen by a moving hull).
2. ``--seeds N`` runs of each ``--modes`` mode with the estimator on: safe (``h >= 0``
   on the true trajectory) and goal reached? Exits with status 1 if any run fails.

A progress bar on stderr counts the closed-loop runs (each takes tens of seconds).

Run: ``python examples/estimation_study.py [--seeds 5] [--modes filter,rmpc-cbf] [--t-max 90]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from asv_safety import load_scenario, simulate
from asv_safety.compare import format_cell

ROOT = Path(__file__).resolve().parents[1]
NAMES = ["x (m)", "y (m)", "psi (rad)", "u (m/s)", "v (m/s)", "r (rad/s)", "w_x (N)", "w_y (N)"]


def error_plot(result, path: Path) -> dict[str, float]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = np.column_stack([result.x, result.w])
    est = np.column_stack([result.x_hat, result.w_hat])
    err = est - truth
    err[:, 2] = (err[:, 2] + np.pi) % (2 * np.pi) - np.pi
    sig = np.sqrt(np.array([np.diag(P) for P in result.P]))
    fig, axes = plt.subplots(4, 2, figsize=(12, 10), sharex=True)
    for i, ax in enumerate(axes.T.ravel()):
        ax.plot(result.t, err[:, i], lw=0.8, color="tab:blue", label="error")
        ax.fill_between(result.t, -3 * sig[:, i], 3 * sig[:, i], color="tab:orange", alpha=0.3, label="±3σ")
        ax.set_ylabel(NAMES[i])
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(f"EKF error and 3-sigma bounds: {result.scenario.name} / {result.mode}, seed {result.seed}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    settled = result.t >= 5.0
    rms = np.sqrt(np.mean(err[settled] ** 2, axis=0))
    inside = np.mean(np.abs(err[settled]) <= 3 * sig[settled], axis=0)
    return {**{f"rms {n}": float(v) for n, v in zip(NAMES, rms, strict=True)},
            **{f"within 3 sigma {n}": float(v) for n, v in zip(NAMES, inside, strict=True)}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(ROOT / "configs" / "paper.toml"))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--modes", default="filter,rmpc-cbf")
    parser.add_argument("--t-max", type=float, default=None)
    parser.add_argument("--out", default=str(ROOT / "results" / "estimation"))
    args = parser.parse_args(argv)
    sc = load_scenario(args.scenario)
    if not sc.estimator.enabled:
        print("the scenario has the estimator switched off", file=sys.stderr)
        return 2
    runs = [(mode, seed) for mode in args.modes.split(",") for seed in range(args.seeds)]
    # one bar over every closed-loop run (each takes tens of seconds), on stderr beside the table on stdout
    bar = tqdm(total=len(runs) + (0 if ("filter", 0) in runs else 1), unit="run", file=sys.stderr)
    bar.set_description("filter seed 0 (EKF errors)")
    first = simulate(sc, mode="filter", seed=0, t_max=args.t_max)
    bar.update(1)
    stats = error_plot(first, Path(args.out) / "errors.png")
    for k, v in stats.items():
        print(f"{k:>24}: {v:.4f}")
    ok = True
    print("\n| mode | seed | outcome | least clearance obstacle (m) | least clearance bank (m) | time to goal | "
          "fallbacks |")
    print("|---|---|---|---|---|---|---|", flush=True)
    for mode, seed in runs:
        if (mode, seed) == ("filter", 0):
            r = first
        else:
            bar.set_description(f"{mode} seed {seed}")
            r = simulate(sc, mode=mode, seed=seed, t_max=args.t_max)
            bar.update(1)
        s = r.summary()
        ok &= s["outcome"] == "success"
        tqdm.write(f"| {mode} | {seed} | {s['outcome']} | {format_cell(s['min_clearance_obstacle'], '.3f')} | "
                   f"{format_cell(s['min_clearance_border'], '.3f')} | {format_cell(s['time_to_goal'], '.1f')} | "
                   f"{s['fallbacks']} |", file=sys.stdout)
    bar.close()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
