"""Minari's side of `pd data export --format minari` and `pd data import
--format minari`: the one place that touches Minari's on-disk format, and it
does so through Minari's own API (minari 0.5.4, HDF5 storage).

`pd` runs it with the set-up's venv (`scripts/setup.sh --venv`) and checks
everything it hands over; the project's files are written by `pd` alone
(`Dataset::write`), so a round trip gives them back byte for byte.

    python scripts/minari_io.py export JOB.json
        JOB: {"root": ROOT, "bundles": [BUNDLE, ...]}. Each bundle is a
        safetensors file `pd` wrote (the episodes of one suite and quality,
        flat, with the spaces' bounds and, under the header key "minari",
        the dataset id and the dataset's and the episodes' metadata); each
        becomes the Minari dataset ROOT/<dataset id>.

    python scripts/minari_io.py import JOB.json
        JOB: {"sources": [{"path": DIR} or {"id": ID}, ...], "bundles":
        [BUNDLE, ...]}. Reads each Minari dataset (by its folder, or by id
        from MINARI_DATASETS_PATH or ~/.minari/datasets) and writes what it
        holds to the bundle beside it: every episode's arrays as they are
        (`episode/<n>/<field>`), and as JSON the spaces' kind, dtype and
        shape and the dataset's and the episodes' metadata.

Either prints one JSON object on stdout. A dataset that cannot be read is
reported as {"problem": {"dataset", "episode", "field", "problem"}} with
exit status 3, for `pd` to turn into its error; anything else is a bug and
ends with Python's traceback.
"""

import json
import math
import os
import pathlib
import sys
import warnings

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

# The fields of a Minari episode, in the order they are reported.
FIELDS = ("observations", "actions", "rewards", "terminations", "truncations")
PROBLEM_STATUS = 3


class Problem(Exception):
    """A dataset that cannot be read: which one, which episode, which field."""

    def __init__(self, dataset, problem, episode=None, field=None):
        super().__init__(problem)
        self.report = {"dataset": dataset, "episode": episode, "field": field, "problem": problem}


def plain(value):
    """Episode metadata (numpy scalars and arrays from HDF5 attributes) as
    JSON values; non-finite numbers as the strings "nan", "inf", "-inf"."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return plain(value.item())
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def flat(metadata, parent=""):
    """Nested episode metadata as Minari's HDF5 storage keeps it: one
    attribute per leaf, named by its path (`task_params/goal_vel`), which
    Minari's reader nests again."""
    result = {}
    for key, value in metadata.items():
        name = f"{parent}/{key}" if parent else key
        if isinstance(value, dict):
            result.update(flat(value, name))
        elif value is not None:
            result[name] = value
    return result


def box(arrays, name):
    from gymnasium.spaces import Box

    return Box(low=arrays[f"{name}_low"], high=arrays[f"{name}_high"], dtype=np.float32)


def export(job):
    # Minari writes under MINARI_DATASETS_PATH: the staging folder `pd` moves
    # each finished dataset out of, never the user's ~/.minari.
    os.environ["MINARI_DATASETS_PATH"] = job["root"]
    import minari
    from minari.data_collector import EpisodeBuffer

    made = []
    for bundle in job["bundles"]:
        arrays = load_file(bundle)
        with safe_open(bundle, framework="np") as f:
            header = json.loads(f.metadata()["minari"])
        observation_space, action_space = box(arrays, "observation"), box(arrays, "action")
        width = observation_space.shape[0]
        # Minari holds T + 1 observations per episode, the last one the
        # observation after the last step; pd's datasets never recorded it,
        # so it is NaN (docs/datasets.md, "Minari").
        missing = np.full((1, width), np.nan, dtype=np.float32)
        buffers, start = [], 0
        for end in arrays["episode_ends"].tolist():
            buffers.append(
                EpisodeBuffer(
                    observations=np.concatenate([arrays["observations"][start:end], missing]),
                    actions=arrays["actions"][start:end],
                    rewards=arrays["rewards"][start:end],
                    terminations=arrays["terminations"][start:end].astype(bool),
                    truncations=arrays["truncations"][start:end].astype(bool),
                    # No step information was recorded; Minari's readers
                    # expect a dict.
                    infos={},
                )
            )
            start = end
        with warnings.catch_warnings():
            # pd's datasets come from no registered Gymnasium environment and
            # no public repository: say nothing of the fields left unset.
            warnings.filterwarnings(
                "ignore", message=r"(`(code_permalink|author_email|eval_env)` is set to None|env_spec is None)"
            )
            dataset = minari.create_dataset_from_buffers(
                dataset_id=header["dataset_id"],
                buffer=buffers,
                observation_space=observation_space,
                action_space=action_space,
                algorithm_name=header["algorithm_name"],
                author=header["author"],
                description=header["description"],
                data_format="hdf5",
            )
        dataset.storage.update_metadata(header["metadata"])
        dataset.storage.update_episode_metadata([flat(m) for m in header["episodes"]])
        made.append(
            {
                "dataset_id": dataset.id,
                "episodes": dataset.total_episodes,
                "steps": dataset.total_steps,
            }
        )
    return {"datasets": made}


def open_dataset(source):
    import minari
    from minari.dataset.minari_dataset import parse_dataset_id

    if "path" in source:
        name = source["path"]
        folder = pathlib.Path(name)
        data = folder / "data" if (folder / "data" / "metadata.json").is_file() else folder
        if not (data / "metadata.json").is_file():
            raise Problem(name, f"not a Minari dataset folder: neither {folder}/data/metadata.json nor {folder}/metadata.json exists")
        try:
            return minari.MinariDataset(data), data
        except Exception as e:
            raise Problem(name, f"Minari cannot open it: {type(e).__name__}: {e}")
    name = source["id"]
    try:
        parse_dataset_id(name)
    except ValueError as e:
        raise Problem(name, f"neither a folder nor a Minari dataset id: {e}")
    root = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
    try:
        dataset = minari.load_dataset(name)
    except FileNotFoundError:
        raise Problem(name, f"not found among the local Minari datasets in {root}: set MINARI_DATASETS_PATH to the folder that holds it, or give the dataset's folder")
    except Exception as e:
        raise Problem(name, f"Minari cannot open it: {type(e).__name__}: {e}")
    return dataset, dataset.storage.data_path


def space(value):
    """What `pd` checks of a space: its kind, and a Box's dtype and shape."""
    from gymnasium.spaces import Box

    if not isinstance(value, Box):
        return {"type": type(value).__name__}
    return {"type": "Box", "dtype": str(value.dtype), "shape": list(value.shape)}


def read_episode(name, dataset, position, index, tensors):
    try:
        episode = next(iter(dataset.iterate_episodes([index])))
    except Exception as e:
        message = f"{type(e).__name__}: {e}"
        field = next((f for f in FIELDS if f in message), None)
        what = f"{field} is missing or unreadable" if field else "the episode cannot be read"
        raise Problem(name, f"{what} (Minari: {message})", episode=position, field=field)
    for field in FIELDS:
        value = getattr(episode, field)
        if not isinstance(value, np.ndarray):
            raise Problem(name, f"{field} is a {type(value).__name__}, expected an array (pd datasets hold Box observations and actions)", position, field)
        if not (np.issubdtype(value.dtype, np.number) or value.dtype == np.bool_):
            raise Problem(name, f"{field} has dtype {value.dtype}, expected numbers", position, field)
        tensors[f"episode/{position}/{field}"] = np.ascontiguousarray(value.astype(value.dtype.newbyteorder("<")))


def import_(job):
    read = []
    for source, bundle in zip(job["sources"], job["bundles"]):
        dataset, data_path = open_dataset(source)
        name = dataset.id
        from minari.dataset.minari_storage import MinariStorage

        metadata = MinariStorage.read_raw_metadata(data_path)
        # The spaces go as `space` gives them; their serialised form holds
        # -Infinity, which is not JSON.
        metadata.pop("observation_space", None)
        metadata.pop("action_space", None)
        tensors = {}
        header = {
            "dataset_id": name,
            "metadata": plain(metadata),
            "observation_space": space(dataset.observation_space),
            "action_space": space(dataset.action_space),
            "episodes": [],
        }
        indices = [int(i) for i in dataset.episode_indices]
        metadatas = list(dataset.storage.get_episode_metadata(indices))
        for position, (index, episode_metadata) in enumerate(zip(indices, metadatas)):
            read_episode(name, dataset, position, index, tensors)
            header["episodes"].append({"id": index, "metadata": plain(episode_metadata)})
        save_file(tensors, bundle, metadata={"minari": json.dumps(header, allow_nan=False)})
        read.append({"dataset_id": name, "episodes": len(indices)})
    return {"datasets": read}


def main(argv):
    if len(argv) != 3 or argv[1] not in ("export", "import"):
        sys.exit(f"usage: {argv[0]} export|import JOB.json (run by `pd data export/import --format minari`)")
    with open(argv[2]) as f:
        job = json.load(f)
    try:
        result = export(job) if argv[1] == "export" else import_(job)
    except Problem as p:
        print(json.dumps({"problem": p.report}))
        sys.exit(PROBLEM_STATUS)
    print(json.dumps(result))


if __name__ == "__main__":
    main(sys.argv)
