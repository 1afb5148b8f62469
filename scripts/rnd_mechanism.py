"""The RND mechanism behind "RND -1.0": how the clipped bonus evolves over training.

Trains RND (DQN + RND, shift 0) online on MiniGrid-FourRooms-7x7-v0 with the release's
predictor optimizer (gradients never zeroed) and with the corrected one (zeroed every
step), everything else the ``paper`` preset (the reward-shifting authors' release), and
records after every update the mean clipped bonus the predictor pays

* the minibatch's states (what the Q-update sees), and
* a fixed set of states never stored in the buffer (fresh episodes of other seeds): the
  bonus an unseen state would get -- the novelty signal exploration needs.

Sun et al. (arXiv 2209.07288) shift RND's reward by -1.0 / -1.5 on the premise that the
clipped bonus is close to +1; this shows for which optimizer that premise holds.

    python scripts/rnd_mechanism.py --steps 3000 --out leaderboards/rnd-mechanism
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import torch

from offshift.online import build

ENV = "MiniGrid-FourRooms-7x7-v0"


def unseen_states(setup, n: int = 256, seed: int = 10_000) -> torch.Tensor:
    """States from random-action episodes of reset seeds the run never uses."""
    env = setup.collector.env
    rng = np.random.default_rng(seed)
    states = []
    episode = 0
    while len(states) < n:
        obs, _ = env.reset(seed=seed + episode)
        episode += 1
        done = False
        while not done and len(states) < n:
            states.append(np.asarray(obs, dtype=np.float32))
            obs, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
            done = term or trunc
    return torch.from_numpy(np.stack(states))


def trace(optimizer: str, steps: int, seed: int, overrides: dict) -> dict[str, list[float]]:
    torch.manual_seed(seed)
    s = build("rnd", ENV, seed=seed, buffer_size=max(steps, 1000), overrides={**overrides, "rnd_optimizer": optimizer})
    probe = unseen_states(s)
    s.collector.env.reset(seed=0)  # the probe used the env: the collector resets its own episodes
    s.collector._obs = None
    out: dict[str, list[float]] = {"step": [], "batch_bonus": [], "unseen_bonus": []}
    for t in range(steps):
        s.collector.collect(s.agent, s.buffer, 1)
        m = s.agent.update(s.buffer.sample(s.config.batch_size))
        if t % 10 == 0 or t == steps - 1:
            out["step"].append(t + 1)
            out["batch_bonus"].append(float(m["bonus"]))
            out["unseen_bonus"].append(float(s.agent.bonus(probe).mean()))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rnd-width", type=int, default=512, help="RND hidden and output width (the release: 512)")
    p.add_argument("--out", type=Path, default=None, help="folder for rnd-bonus.csv/.png/.json (default: print only)")
    args = p.parse_args(argv)
    w = args.rnd_width
    overrides = {"rnd_hidden": (w, w), "rnd_out": w}
    traces = {opt: trace(opt, args.steps, args.seed, overrides) for opt in ("release", "corrected")}
    for opt, tr in traces.items():
        at = {n: tr["unseen_bonus"][min(range(len(tr["step"])), key=lambda i: abs(tr["step"][i] - n))]
              for n in (10, 100, 500, 1000, args.steps)}
        print(f"{opt:9s} unseen-state bonus at update " + ", ".join(f"{k}: {v:.3f}" for k, v in at.items()))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        with open(args.out / "rnd-bonus.csv", "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(["optimizer", "update", "batch_bonus", "unseen_bonus"])
            for opt, tr in traces.items():
                for row in zip(tr["step"], tr["batch_bonus"], tr["unseen_bonus"]):
                    wr.writerow([opt, *row])
        meta = {"command": "python " + " ".join(["scripts/rnd_mechanism.py",
                                                 *(argv if argv is not None else sys.argv[1:])]),
                "env": ENV, "steps": args.steps, "seed": args.seed, "rnd_width": w}
        (args.out / "rnd-bonus.json").write_text(json.dumps(meta, indent=2) + "\n")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
        for ax, key, title in zip(axes, ("batch_bonus", "unseen_bonus"), ("minibatch states", "states never visited")):
            for opt, colour in (("release", "tab:red"), ("corrected", "tab:blue")):
                label = "release (gradients accumulate)" if opt == "release" else "corrected (zero_grad each step)"
                ax.plot(traces[opt]["step"], traces[opt][key], color=colour, label=label)
            ax.axhline(1.0, color="grey", lw=0.8, ls="--")
            ax.set_title(f"clipped RND bonus on {title}")
            ax.set_xlabel("update (= env step)")
            ax.set_ylim(-0.03, 1.05)
        axes[0].set_ylabel("mean clip(error, 0, 1)")
        axes[0].legend(loc="center right", fontsize=8)
        fig.suptitle(f"{ENV}, RND {w}-wide, seed {args.seed}", fontsize=10)
        fig.tight_layout()
        fig.savefig(args.out / "rnd-bonus.png", dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
