"""How long does the G1 stay up on a reference batch without a learnt policy?

Two constant controllers in the trainer's env, every episode from the clip's first frame, no domain
randomisation: ``zero`` (PD to the default pose) and ``replay`` (open-loop PD replay of the
reference: the joint targets of its next frame). Prints the median / min / max time until a
termination and which terms ended the episodes. A batch whose replay falls within a second asks
the policy to learn balance before anything else.

Usage: ``python scripts/replay_check.py REFERENCES [--task punch] [--envs 16] [--seconds 9]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from services.trainer.env import EnvConfig, G1TrackingEnv
from services.trainer.references import ReferenceBank, load_trajectories
from services.trainer.tasks import make_task


def main() -> None:
    """Run both controllers and print one line each."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("references", type=Path)
    p.add_argument("--task", default="punch")
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--seconds", type=float, default=9.0)
    args = p.parse_args()
    bank = ReferenceBank.from_trajectories(load_trajectories(args.references), 50.0)
    task = make_task(args.task)
    for mode in ("zero", "replay"):
        env = G1TrackingEnv(task, bank, args.envs, EnvConfig(randomize=False, adaptive_sampling=False))
        alive = np.ones(args.envs, dtype=bool)
        length = np.zeros(args.envs)
        ended: dict[str, int] = {}
        try:
            for _ in range(round(args.seconds * env.hz)):
                a = np.zeros((args.envs, env.num_actions))
                if mode == "replay":
                    nxt = bank.joint_pos[env._ref_index(1)][:, env.action_idx]
                    a[:, : len(env.action_idx)] = (nxt - env.default_pos[env.action_idx]) / env._action_scales
                _, _, done, extras = env.step(torch.from_numpy(a).float())
                failed = done.numpy() & alive & ~extras["time_outs"].numpy()
                for name, hit in env.termination_hits.items():
                    ended[name] = ended.get(name, 0) + int((hit & failed).sum())
                length += alive
                alive &= ~done.numpy()
        finally:
            env.close()
        t = length / env.hz
        print(
            f"{mode}: stood {np.median(t):.2f} s median (min {t.min():.2f}, max {t.max():.2f}) "
            f"of {args.seconds:g} s; first episodes ended by {ended}"
        )


if __name__ == "__main__":
    main()
