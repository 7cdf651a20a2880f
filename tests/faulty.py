"""Fault-injection policies (tests only): each misbehaves in one named way.

They are loaded by `bench run --policy tests.faulty:Name`, i.e. through the same plugin path a
researcher's own policy takes.
"""

import os
import signal
import time
from pathlib import Path

import numpy as np

from policies.builtin import RandomPolicy


class RaisingPolicy(RandomPolicy):
    name = "raising"

    def act(self, obs):
        raise RuntimeError("injected policy failure")


class NaNPolicy(RandomPolicy):
    name = "nan"

    def act(self, obs):
        a = super().act(obs)
        a[0, 0] = np.nan
        return a


class WrongShapePolicy(RandomPolicy):
    name = "wrong_shape"

    def act(self, obs):
        return np.zeros((4, 6))


class _OncePer(RandomPolicy):
    """Misbehaves on the first attempt of init state ``bad_init`` only (a marker file says so)."""

    def __init__(self, marker_dir: str, bad_init: int = 0, **config):
        super().__init__(**config)
        self.marker_dir, self.bad_init = Path(marker_dir), int(bad_init)
        self.config.update(marker_dir=marker_dir, bad_init=bad_init)

    def reset(self, episode):
        super().reset(episode)
        self._episode = episode

    def first_time(self) -> bool:
        if self._episode.init_state != self.bad_init:
            return False
        marker = self.marker_dir / f"{self.name}-{self._episode.episode_key}"
        if marker.exists():
            return False
        marker.write_text("1")
        return True


class CrashOncePolicy(_OncePer):
    name = "crash_once"

    def act(self, obs):
        if self.first_time():
            os.kill(os.getpid(), signal.SIGKILL)  # the worker dies mid-episode
        return super().act(obs)


class CrashThenUnloadablePolicy(CrashOncePolicy):
    """Kills its worker once; after that it can no longer be loaded (as on a node that lost its
    GPU or its checkpoint mount), so the worker started in its place fails to start."""

    name = "crash_then_unloadable"

    def __init__(self, marker_dir: str, bad_init: int = 0, **config):
        if any(Path(marker_dir).glob(f"{self.name}-*")):
            (Path(marker_dir) / "refused").write_text("1")
            raise RuntimeError("injected: the policy cannot be loaded any more")
        super().__init__(marker_dir, bad_init, **config)

    def act(self, obs):
        # a surviving worker holds its episode until the replacement has failed (and 5 s more
        # for the driver to see it: its loop looks once a second), so the sweep does not end
        # before the driver gives the replacement up
        crashed = any(self.marker_dir.glob(f"{self.name}-*"))
        if crashed and not getattr(self, "_waited", False):
            self._waited = True
            t0 = time.time()
            while not (self.marker_dir / "refused").exists() and time.time() - t0 < 120:
                time.sleep(0.1)
            time.sleep(5)
        return super().act(obs)


class SlowToLoadPolicy(RandomPolicy):
    """Takes an hour to load (a checkpoint on a mount that stopped answering)."""

    name = "slow_to_load"

    def __init__(self, **config):
        time.sleep(3600)
        super().__init__(**config)


class HangOncePolicy(_OncePer):
    name = "hang_once"

    def act(self, obs):
        if self.first_time():
            time.sleep(3600)  # past any watchdog
        return super().act(obs)


class TornWriteOncePolicy(_OncePer):
    """Dies half-way through a message to the parent, as a worker killed mid-write would: it
    writes the start of a frame on every pipe it can write to, then exits."""

    name = "torn_write_once"

    def act(self, obs):
        if self.first_time():
            import gc
            import struct
            from multiprocessing.connection import Connection

            for c in [o for o in gc.get_objects() if isinstance(o, Connection)]:
                if c.writable and not c.closed:
                    os.write(c.fileno(), struct.pack("!i", 4096) + b"half a row")
            os._exit(9)
        return super().act(obs)


class DictChunkPolicy(RandomPolicy):
    """Returns openpi's reply dict instead of the chunk inside it."""

    name = "dict_chunk"

    def act(self, obs):
        return {"actions": super().act(obs)}


class BatchFaultsPolicy(RandomPolicy):
    """A batch-capable policy that misbehaves in a batch (``--envs-per-worker 2``), by ``mode``:

    - ``crash_in_batch``: kills its worker whenever init state 0 is in a batched call with
      another episode (alone, it acts normally);
    - ``nan_then_crash``: ends init state 1 at its first query (a NaN chunk: a finished,
      failed episode), then kills the worker once while init state 0 goes on alone.
    """

    name = "batch_faults"
    batched = True

    def __init__(self, marker_dir: str, mode: str, **config):
        super().__init__(**config)
        self.marker_dir, self.mode = Path(marker_dir), mode
        self.config.update(marker_dir=marker_dir, mode=mode)
        self.init_of: dict[str, int] = {}

    def reset(self, episode):
        super().reset(episode)
        self.init_of[episode.episode_key] = episode.init_state

    def act_batch(self, observations):
        inits = [self.init_of[o["episode_key"]] for o in observations]
        if self.mode == "crash_in_batch" and 0 in inits:
            os.kill(os.getpid(), signal.SIGKILL)
        out = [super(BatchFaultsPolicy, self).act(o) for o in observations]
        if self.mode == "nan_then_crash":
            for i, init in enumerate(inits):
                if init == 1:
                    out[i] = np.full_like(out[i], np.nan)
        return out

    def act(self, obs):
        marker = self.marker_dir / f"{self.name}-{obs['episode_key']}"
        if self.mode == "nan_then_crash" and self.init_of[obs["episode_key"]] == 0 \
                and not marker.exists():
            marker.write_text("1")
            os.kill(os.getpid(), signal.SIGKILL)
        return super().act(obs)


class SeesGpusPolicy(RandomPolicy):
    """Says, in its config (so in the identity a worker reports when ready), which GPUs its
    process was given."""

    name = "sees_gpus"

    def __init__(self, **config):
        super().__init__(**config)
        self.config["seen_cuda_visible_devices"] = os.environ.get("CUDA_VISIBLE_DEVICES")


class UnloadablePolicy(RandomPolicy):
    """Its values pass every check before the run; loading it (in the worker) fails."""

    def __init__(self, **config):
        raise ValueError("injected: the checkpoint cannot be loaded")
