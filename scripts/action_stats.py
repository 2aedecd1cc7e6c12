"""How imitable a suite's expert actions are: per-dimension variance and
lag-1 autocorrelation within each episode, over every expert file of a data
root. Run with the set-up's venv:

    .cache/venv/bin/python scripts/action_stats.py datasets cheetah-vel
"""
import glob
import sys

import numpy as np
from safetensors.numpy import load_file


def main(root: str, suite: str) -> None:
    files = sorted(glob.glob(f"{root}/{suite}/task*-expert.safetensors"))
    if not files:
        sys.exit(f"no expert files under {root}/{suite}: make them with `pd collect --suite {suite} --quality expert --out {root}`")
    actions, lags = [], []
    for path in files:
        data = load_file(path)
        start = 0
        for end in data["episode_ends"]:
            # episode_ends holds each episode's exclusive end.
            episode = data["actions"][start : int(end)]
            start = int(end)
            actions.append(episode)
            varying = [i for i in range(episode.shape[1]) if episode[:, i].std() > 0]
            lags.extend(np.corrcoef(episode[:-1, i], episode[1:, i])[0, 1] for i in varying)
    all_actions = np.concatenate(actions)
    print(f"{suite}: {len(files)} expert files, {len(actions)} episodes; per-dimension action variance {all_actions.var(0).mean():.3f}, lag-1 autocorrelation within episodes {np.mean(lags):.3f}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
