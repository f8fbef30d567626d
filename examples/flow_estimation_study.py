"""Flow-estimate error of every ``[estimator] flow_model`` on three flow fields, closed loop.

Each run is a ``filter`` closed loop (``simulate``) with the estimator in the loop. The error at
instant ``k`` is ``|w_hat_k - w(p_k)|``: the estimate against the true flow at the vessel's true
position. The RMSE is taken

- on a uniform cross-flow (``configs/narrows.toml``, ``[0.3, -0.8]`` N) after 10 s;
- on the paper's field (``configs/paper.toml``) after 10 s, while the vessel moves (speed over
  0.1 m/s);
- on the river current of ``configs/bend.toml`` after 10 s.

"2 s ahead" is the error of the prediction made at ``k`` for the position reached at
``k + 10`` (the controllers' horizon): ``|flow_prediction_k(p_{k+10}) - w(p_{k+10})|``.

``random-walk-slow`` is the random walk with ``sigma_flow_rate = 0.05`` (the tuning
``configs/narrows.toml`` ships for its steady flow).

Run: ``python examples/flow_estimation_study.py [--seeds 3] [--t-max T] [--fields uniform,paper,river]
[--options random-walk,random-walk-slow,multi-rate,linear-field,path-field]``
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings
from pathlib import Path

import numpy as np

from asv_safety import load_scenario, simulate
from asv_safety.estimation import make_estimator
from asv_safety.flow_estimation import MultiRateEstimator

ROOT = Path(__file__).resolve().parents[1]
AHEAD = 10
OPTIONS = {
    "random-walk": {"flow_model": "random-walk"},
    "random-walk-slow": {"flow_model": "random-walk", "sigma_flow_rate": 0.05},
    "multi-rate": {"flow_model": "multi-rate"},
    "linear-field": {"flow_model": "linear-field"},
    "path-field": {"flow_model": "path-field"},
}
"""Estimator settings compared (every other ``[estimator]`` key at its default)."""
FIELDS = {"uniform": "narrows", "paper": "paper", "river": "bend"}
"""Flow field -> the shipped scenario that has it."""


class Recording:
    """Wraps an estimator and keeps, at each instant, what it predicts for any position."""

    def __init__(self, inner):
        self.inner, self.predictions = inner, []

    def reset(self, t, x0):
        self.predictions = []
        self.inner.reset(t, x0)

    def step(self, t, F_prev, z):
        out = self.inner.step(t, F_prev, z)
        members = self.inner.members if isinstance(self.inner, MultiRateEstimator) else [self.inner]
        weights = self.inner.probabilities.copy() if len(members) > 1 else np.ones(1)
        snapshot = [(f.ekf.x.ravel().copy(), f.ekf.flow) for f in members]
        self.predictions.append(lambda q, weights=weights, snapshot=snapshot:
                                sum(p * flow.at(xa, q) for p, (xa, flow) in zip(weights, snapshot, strict=True)))
        return out

    @property
    def covariance(self):
        return self.inner.covariance

    def flow_prediction(self, positions):
        return self.inner.flow_prediction(positions)


def _scenario(name: str, overrides: dict) -> object:
    sc = load_scenario(ROOT / "configs" / f"{name}.toml")
    defaults = dataclasses.replace(type(sc.estimator)(), enabled=True)  # every estimator key at its default
    return sc.replace(estimator=dataclasses.replace(defaults, **overrides))


def run(name: str, overrides: dict, seed: int, t_max: float | None) -> dict:
    sc = _scenario(name, overrides)
    rng_prior = np.random.default_rng(seed).spawn(3)[2]  # the stream simulate gives the estimator
    est = Recording(make_estimator(sc, rng_prior))
    r = simulate(sc, mode="filter", seed=seed, estimator=est, t_max=t_max)
    err = np.linalg.norm(r.w_hat - r.w, axis=1)
    keep = r.t >= 10.0
    if name == "paper":
        keep &= np.hypot(r.x[:, 3], r.x[:, 4]) > 0.1
    field = r.scenario.flow_field()
    ahead = [np.linalg.norm(est.predictions[k](r.x[k + AHEAD, None, :2])[0] - field(r.x[k + AHEAD, :2]))
             for k in range(len(r.t) - AHEAD) if keep[k]]
    s = r.summary()
    return {"rmse": float(np.sqrt(np.mean(err[keep] ** 2))), "ahead": float(np.sqrt(np.mean(np.square(ahead)))),
            "safe": s["safe"], "reached": s["reached_goal"]}


def main(argv: list[str] | None = None) -> dict[tuple[str, str], dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--t-max", type=float, default=None, help="override every scenario's t_max (s)")
    parser.add_argument("--fields", default=",".join(FIELDS))
    parser.add_argument("--options", default=",".join(OPTIONS))
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    table = {}
    print("| flow_model | field | RMSE at the vessel (N) | 2 s ahead (N) | seeds | safe and reached |")
    print("|---|---|---|---|---|---|")
    for option in args.options.split(","):
        for field in args.fields.split(","):
            runs = [run(FIELDS[field], OPTIONS[option], seed, args.t_max) for seed in range(args.seeds)]
            rmse = np.array([x["rmse"] for x in runs])
            ahead = np.array([x["ahead"] for x in runs])
            ok = f"{sum(x['safe'] and x['reached'] for x in runs)}/{len(runs)}"
            table[option, field] = {"rmse": float(rmse.mean()), "ahead": float(ahead.mean()), "runs": runs}
            print(f"| {option} | {field} | {rmse.mean():.3f} ({rmse.min():.3f}–{rmse.max():.3f}) | "
                  f"{ahead.mean():.3f} | {len(runs)} | {ok} |", flush=True)
    return table


if __name__ == "__main__":
    main()
    sys.exit(0)
