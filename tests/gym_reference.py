"""Gymnasium's side of the conformance test.

Reads a JSON request on stdin: {"env_id": "HalfCheetah-v5" | "Ant-v5",
"xml_file": path, "qpos": [...], "qvel": [...], "actions": [[...], ...],
"theta": heading (ant only)}. Runs Gymnasium's own environment on the same
XML from the same state with the same actions and prints one JSON line per
step: qpos, qvel, obs, Gymnasium's reward terms (from its info dict) and,
for the ant, the direction-projected forward velocity and cfrc_ext-based
contact cost computed from Gymnasium's state.
"""
import json
import math
import sys

import gymnasium as gym
import numpy as np

request = json.load(sys.stdin)
env_id = request["env_id"]
kwargs = {"xml_file": request["xml_file"]}
if env_id == "Ant-v5":
    # The ant-dir observation has no contact forces.
    kwargs["include_cfrc_ext_in_observation"] = False
env = gym.make(env_id, **kwargs).unwrapped
env.reset(seed=0)
env.set_state(np.array(request["qpos"]), np.array(request["qvel"]))

for action in request["actions"]:
    torso_before = env.data.body("torso").xpos.copy()
    obs, reward, terminated, truncated, info = env.step(np.array(action))
    torso_after = env.data.body("torso").xpos.copy()
    line = {
        "qpos": env.data.qpos.tolist(),
        "qvel": env.data.qvel.tolist(),
        "obs": obs.tolist(),
        "torso_xpos": torso_after.tolist(),
        "terminated": bool(terminated),
        "info": {k: float(v) for k, v in info.items()},
    }
    if env_id == "Ant-v5":
        theta = request["theta"]
        velocity = (torso_after[:2] - torso_before[:2]) / env.dt
        line["forward_reward"] = float(velocity[0] * math.cos(theta) + velocity[1] * math.sin(theta))
        line["contact_cost"] = float(0.5e-3 * np.sum(np.square(np.clip(env.data.cfrc_ext, -1.0, 1.0))))
    print(json.dumps(line))
    if terminated:
        break
