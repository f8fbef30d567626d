"""Drive an asv_safety controller from a loop of your own.

Your simulator, your integrator, your logging: the library only supplies the
controller. Here the "plant" is a hand-written explicit-midpoint integrator
of a CyberShip II whose mass is 10 % off the controller's model, with the
paper's flow field, and the log is a plain list of dicts.

``--method rti`` (or ``sqp``) solves the optimization modes' NLP by real-time iterations (or an SQP to
convergence) instead of IPOPT: one word, the same controller otherwise.

Run: ``python examples/custom_loop.py [--scenario configs/paper.toml] [--mode filter] [--method converged]
[--t-max 20]``
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from asv_safety import CyberShipII, load_scenario, make_controller

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(ROOT / "configs" / "paper.toml"))
    parser.add_argument("--mode", default="mpc-cbf")
    parser.add_argument("--method", default="converged", choices=["converged", "rti", "sqp"])
    parser.add_argument("--t-max", type=float, default=20.0)
    args = parser.parse_args(argv)

    scenario = load_scenario(args.scenario)
    scenario = scenario.replace(controller=dataclasses.replace(scenario.controller, method=args.method))
    controller = make_controller(scenario, args.mode)
    barriers = scenario.barrier_set()
    flow = scenario.flow_field()

    # My own plant: a heavier hull than the controller believes, integrated my way.
    plant = CyberShipII(scenario.vessel.replace(m=1.1 * scenario.vessel.m))
    dt, sub = controller.dt, 10
    x = scenario.x0.copy()
    log: list[dict] = []
    for k in range(int(args.t_max / dt)):
        w_here = flow(x[:2])
        F, info = controller.step(x, w_here)  # perfect state/flow knowledge in this loop
        log.append({"t": k * dt, "x": x.copy(), "F": F, "status": info.status.value,
                    "binding": info.binding, "ms": 1e3 * info.step_time,
                    "h_min": float(barriers.values(x[:2]).min())})
        h = dt / sub
        for _ in range(sub):  # explicit midpoint, flow re-evaluated along the path
            k1 = plant.derivatives(x, F, flow(x[:2]))
            xm = x + 0.5 * h * k1
            x = x + h * plant.derivatives(xm, F, flow(xm[:2]))
    h_min = min(row["h_min"] for row in log)
    print(f"{len(log)} steps of {args.mode} ({args.method}): final position {np.round(x[:2], 2)}, min h {h_min:.3f}, "
          f"median step {np.median([r['ms'] for r in log]):.1f} ms")
    return log


if __name__ == "__main__":
    main()
