"""Stand-in policies for the trace, goal and recording tests
(``--policy tests.standins.traces:Name``)."""

from pathlib import Path

import numpy as np

from policies.builtin import RandomPolicy
from policies.scripted import ScriptedPolicy


class DumpImagesPolicy(RandomPolicy):
    """Random actions; saves the camera images it is shown at each query to ``dump_dir``
    (``<episode_key>_<query>.npz``), so a test can compare them with what was recorded."""

    name = "dump_images"

    def __init__(self, dump_dir: str, **config):
        super().__init__(**config)
        self.dump_dir = Path(dump_dir)
        self.config.update(dump_dir=dump_dir)

    def reset(self, episode):
        super().reset(episode)
        self._key, self._q = episode.episode_key, 0

    def act(self, obs):
        np.savez(self.dump_dir / f"{self._key}_{self._q}.npz", agentview=obs["agentview_image"],
                 wrist=obs["wrist_image"])
        self._q += 1
        return super().act(obs)


class BlockSideOutputsPolicy(RandomPolicy):
    """Random actions; for init state ``bad_init`` it puts a folder where the episode's trace
    and recording are to be renamed to (``run_dir/traces/<key>.npz``, ``.../<key>.rrd``), so
    their final rename fails as on a broken disk."""

    name = "block_side_outputs"

    def __init__(self, run_dir: str, bad_init: int = 0, **config):
        super().__init__(**config)
        self.run_dir, self.bad_init = Path(run_dir), int(bad_init)
        self.config.update(run_dir=run_dir, bad_init=bad_init)

    def reset(self, episode):
        super().reset(episode)
        if episode.init_state == self.bad_init:
            for sub, ext in (("traces", "npz"), ("recordings", "rrd")):
                blocker = self.run_dir / sub / f"{episode.episode_key}.{ext}"
                blocker.mkdir(parents=True, exist_ok=True)
                (blocker / "keep").write_text("a folder, not the file")


class GraspThenHoldPolicy(ScriptedPolicy):
    """The scripted baseline until it has lifted its object, then it holds still, the object
    in its closed gripper: it grasps but never places."""

    name = "grasp_then_hold"

    def act(self, obs):
        if self.phase in ("transport", "lower", "release", "retreat", "done"):
            self._holding_still = True
        if getattr(self, "_holding_still", False):
            return self._action(obs, obs["eef_pos"], 1.0)
        return super().act(obs)

    def reset(self, episode):
        super().reset(episode)
        self._holding_still = False
