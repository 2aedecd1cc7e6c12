"""Minari's own view of datasets, for tests/minari.rs (run with the venv of
`scripts/setup.sh --venv`):

    minari_reference.py read ROOT
        every Minari dataset under ROOT as minari.load_dataset gives it: its
        spaces, and each episode's length, return (summed step by step in
        float64, as `pd data info`), task and last observation, as JSON
    minari_reference.py malformed ROOT
        writes three broken cheetah-vel datasets under ROOT with Minari's API
        (one episode's observations one value short, an episode without
        rewards, an episode with no end) and prints their ids as JSON
"""

import json
import math
import os
import sys

import numpy as np


def bounds(values):
    """As `pd env list --json` writes them: numbers, with "inf" and "-inf"."""
    return [v if math.isfinite(v) else ("inf" if v > 0 else "-inf") for v in values.tolist()]


def space(box):
    return {"type": type(box).__name__, "dtype": str(box.dtype), "shape": list(box.shape), "low": bounds(box.low), "high": bounds(box.high)}


def read():
    import minari

    result = {}
    for dataset_id in sorted(minari.list_local_datasets()):
        dataset = minari.load_dataset(dataset_id)
        episodes = []
        metadata = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
        for episode, meta in zip(dataset.iterate_episodes(), metadata):
            total = 0.0
            for r in episode.rewards.tolist():
                total += r
            episodes.append(
                {
                    "length": len(episode),
                    "return": total,
                    "task": int(meta["task"]),
                    "episode_in_file": int(meta["episode_in_file"]),
                    "observations_shape": list(episode.observations.shape),
                    "last_observation_is_nan": bool(np.isnan(episode.observations[-1]).all()),
                    "terminated": bool(episode.terminations[-1]),
                    "truncated": bool(episode.truncations[-1]),
                }
            )
        result[dataset_id] = {
            "observation_space": space(dataset.observation_space),
            "action_space": space(dataset.action_space),
            "total_episodes": dataset.total_episodes,
            "total_steps": dataset.total_steps,
            "algorithm_name": dataset.storage.metadata.get("algorithm_name"),
            "episodes": episodes,
        }
    return result


def malformed(root):
    import h5py
    import minari
    from gymnasium.spaces import Box
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(0)

    def episode(steps=10, width=20, end=True):
        truncations = np.zeros(steps, dtype=bool)
        truncations[-1] = end
        return EpisodeBuffer(
            observations=rng.standard_normal((steps + 1, width)).astype(np.float32),
            actions=rng.uniform(-1, 1, (steps, 6)).astype(np.float32),
            rewards=rng.standard_normal(steps).astype(np.float32),
            terminations=np.zeros(steps, dtype=bool),
            truncations=truncations,
            infos={},
        )

    def create(dataset_id, buffers):
        minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=buffers,
            observation_space=Box(-np.inf, np.inf, (20,), np.float32),
            action_space=Box(-1.0, 1.0, (6,), np.float32),
            algorithm_name="test",
            author="tests/minari.rs",
            description="a broken dataset",
            data_format="hdf5",
        )

    create("broken/observation-width-v0", [episode(), episode(width=19), episode()])
    create("broken/no-rewards-v0", [episode(), episode(), episode()])
    with h5py.File(os.path.join(root, "broken/no-rewards-v0/data/main_data.hdf5"), "a") as f:
        del f["episode_2/rewards"]
    create("broken/no-end-v0", [episode(), episode(end=False)])
    return ["broken/observation-width-v0", "broken/no-rewards-v0", "broken/no-end-v0"]


if __name__ == "__main__":
    command, root = sys.argv[1], sys.argv[2]
    os.environ["MINARI_DATASETS_PATH"] = root
    import warnings

    warnings.simplefilter("ignore")
    print(json.dumps(read() if command == "read" else malformed(root)))
