"""A random policy in the channel, with and without the safety shield: count the collisions.

Nothing is trained: the policy samples a thrust uniformly from the action space at every
step. The same episodes (same seeds, same actions) run twice, once straight into the plant
and once through ``asv_safety.shield`` (the gymnasium environment's ``shielded=True``). An
episode is a collision when the hull touches an obstacle or a bank (``info["constraint_violation"] > 0``).

Needs the ``gym`` extra: ``pip install 'asv_safety[gym]'``.

Run: ``python examples/shielded_random_policy.py [--episodes 20] [--t-max 30]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from asv_safety.envs import ChannelEnv

ROOT = Path(__file__).resolve().parents[1]


def episode(env: ChannelEnv, seed: int) -> dict:
    """One episode of the random policy; what happened."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    least, hit, steps, modified = float("inf"), False, 0, 0
    while True:
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        least = min(least, info["clearance"])
        hit |= info["constraint_violation"] > 0.0
        steps += 1
        modified += int(info.get("shield", {}).get("modified", 0.0) > 0.01)
        if terminated or truncated:
            return {"collision": hit, "least_clearance": least, "steps": steps, "modified": modified}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(ROOT / "configs" / "paper.toml"))
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--t-max", type=float, default=30.0, help="episode length (s)")
    args = parser.parse_args(argv)
    out = {}
    for shielded in (False, True):
        env = ChannelEnv(args.scenario, shielded=shielded, t_max=args.t_max)
        name = "shielded" if shielded else "unshielded"
        runs = [episode(env, seed) for seed in tqdm(range(args.episodes), desc=name, unit="episode", file=sys.stderr)]
        out[name] = {"collisions": sum(r["collision"] for r in runs), "episodes": len(runs),
                     "least_clearance": min(r["least_clearance"] for r in runs),
                     "modified_steps": sum(r["modified"] for r in runs), "steps": sum(r["steps"] for r in runs)}
    print("| policy | episodes | collisions | least clearance (m) | steps the shield changed |")
    print("|---|---|---|---|---|")
    for name, r in out.items():
        changed = f"{r['modified_steps']} of {r['steps']}" if name == "shielded" else "-"
        print(f"| random, {name} | {r['episodes']} | {r['collisions']} | {r['least_clearance']:.3f} | {changed} |")
    return out


if __name__ == "__main__":
    main()
