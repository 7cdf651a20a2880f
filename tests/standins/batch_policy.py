"""A tiny batch-capable stand-in (tests only): stateless, reads both images, logs its batches."""

import json
import time
from pathlib import Path

import numpy as np

from policies.base import Policy


class BatchStandIn(Policy):
    name = "batch_standin"
    batched = True

    def __init__(self, log: str, **config):
        super().__init__(log=log, **config)
        self.log = Path(log)

    def act(self, obs):
        a = np.zeros((5, 7))
        a[:, :3] = np.clip(np.sin(obs["joint_pos"][:3] * 7 + obs["wrist_image"].mean() / 255), -1, 1)
        a[:, 6] = -1
        return a

    def act_batch(self, observations):
        t0 = time.perf_counter()
        images = {o["episode_key"]: int(o["agentview_image"].astype(np.int64).sum())
                  for o in observations}
        chunks = [self.act(o) for o in observations]
        with open(self.log, "a") as f:
            f.write(json.dumps({"n": len(observations), "images": images,
                                "s": time.perf_counter() - t0}) + "\n")
        return chunks
