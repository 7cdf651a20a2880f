"""One mp4 per episode, [agentview | wrist] side by side, named by task, init, seed and outcome.

Frames go to a temporary file named by the episode key (unique across workers), renamed once the
outcome is known, so no worker ever overwrites another's video.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


class Recorder:
    def __init__(self, video_dir, spec, fps: int = 20):
        self.dir = Path(video_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.stem = (f"{spec.task_suite}_task{spec.task_id:02d}_{spec.dimension}"
                     f"_init{spec.init_state:02d}_seed{spec.seed}_{spec.episode_key[:8]}")
        self.tmp = self.dir / f".{self.stem}.partial.mp4"
        self.fps = fps
        self._writer = None

    def add(self, images: dict) -> None:
        import cv2

        frame = np.concatenate([images[k] for k in ("agentview", "wrist") if k in images], axis=1)
        if self._writer is None:
            h, w = frame.shape[:2]
            self._writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"),
                                           self.fps, (w, h))
        self._writer.write(np.ascontiguousarray(frame[:, :, ::-1]))

    def close(self, success: bool) -> Path | None:
        if self._writer is None:
            return None
        self._writer.release()
        final = self.dir / f"{self.stem}_{'success' if success else 'failure'}.mp4"
        os.replace(self.tmp, final)
        return final

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self.tmp.unlink(missing_ok=True)
