"""One mp4 per episode, [agentview | wrist] side by side, named by task, init, seed and outcome.

Frames go to a temporary file named by the episode key (unique across workers), renamed once the
outcome is known, so no worker ever overwrites another's video. A video is a side output: a
recording that fails (the folder cannot be written, the disk is full, the encoder refuses a
frame) never raises into the episode. ``close`` says what was lost and the row is flagged
``video_lost``; the episode's outcome stands. A Ray env actor records into a folder on its own
node and sends each finished file with its row; the driver ``publish``es it into the run dir.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def stem(spec) -> str:
    return (f"{spec.task_suite}_task{spec.task_id:02d}_{spec.dimension}"
            f"_init{spec.init_state:02d}_seed{spec.seed}_{spec.episode_key[:8]}")


def video_name(spec, success: bool) -> str:
    """The finished video's file name: its episode and outcome."""
    return f"{stem(spec)}_{'success' if success else 'failure'}.mp4"


def _drop_other_outcome(video_dir: Path, spec, success: bool) -> None:
    """A run killed after an earlier attempt's rename but before its row: that attempt's video of
    the other outcome must not stay beside this row, saved or lost."""
    try:
        (video_dir / video_name(spec, not success)).unlink(missing_ok=True)
    except OSError:
        pass


def publish(video_dir, spec, success: bool, data: bytes) -> str | None:
    """Write a finished video recorded elsewhere (a Ray actor's node) under its final name in
    ``video_dir``, as ``Recorder.close`` does: by way of ``.partial/``, fsynced before the rename.
    Returns why it was lost, or None."""
    video_dir = Path(video_dir)
    tmp = video_dir / ".partial" / video_name(spec, success)
    try:
        tmp.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, video_dir / video_name(spec, success))
        return None
    except OSError as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        return f"{type(e).__name__}: {e}"
    finally:
        _drop_other_outcome(video_dir, spec, success)


def sweep_partials(video_dir, specs) -> None:
    """Remove the unfinished recordings of ``specs`` from ``video_dir/.partial``, once no worker
    records them: what a worker killed mid-episode left of an episode that then errored for good
    (a retry records over the same file), or a driver killed between a Ray video's write and its
    rename. Only these episodes' files, and never the folder: a sibling shard may be recording
    its own there."""
    part = Path(video_dir) / ".partial"
    try:
        names = set(os.listdir(part))
    except OSError:
        return
    if not names:
        return
    for spec in specs:
        for name in (f"{stem(spec)}.mp4", video_name(spec, True), video_name(spec, False)):
            if name in names:
                try:
                    (part / name).unlink()
                except OSError:
                    pass


NODE_PREFIX = "bench-videos-"


class NodeFolder:
    """A Ray env actor's recording folder on its own node, ``<tmp>/bench-videos-<pid>-<wid>-<token>``,
    with a lock file beside it that the actor holds (flock) for as long as it lives. The lock,
    not the pid, says whether its owner is alive: a pid may belong to another pid namespace
    (containers sharing a /tmp) or be reused. ``sweep`` removes what dead actors left there
    (killed mid-episode, their partial video with it); ``remove`` is the actor's own clean-up."""

    def __init__(self, root: str, wid: int):
        import fcntl
        import secrets

        self.root = root
        self.path = os.path.join(root, f"{NODE_PREFIX}{os.getpid()}-{wid}-{secrets.token_hex(4)}")
        try:
            self._fd: int | None = os.open(self.path + ".lock", os.O_CREAT | os.O_RDWR, 0o600)
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a fresh name: never held
        except OSError:  # an unwritable temp folder: the recorder says so, video by video
            self._fd = None

    def sweep(self) -> None:
        import fcntl
        import shutil

        try:
            entries = os.listdir(self.root)
        except OSError:
            return
        for name in entries:
            if not (name.startswith(NODE_PREFIX) and name.endswith(".lock")):
                continue
            lock = os.path.join(self.root, name)
            if lock == self.path + ".lock":
                continue
            try:
                fd = os.open(lock, os.O_RDWR)
            except OSError:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:  # held: its actor is alive
                os.close(fd)
                continue
            try:
                shutil.rmtree(lock[:-len(".lock")], ignore_errors=True)
                os.unlink(lock)
            except OSError:
                pass
            finally:
                os.close(fd)

    def tidy(self) -> None:
        """After a row: the folder goes once empty (a batch-mate may still be recording)."""
        for d in (os.path.join(self.path, ".partial"), self.path):
            try:
                os.rmdir(d)
            except OSError:
                break

    def remove(self) -> None:
        import shutil

        shutil.rmtree(self.path, ignore_errors=True)
        try:
            os.unlink(self.path + ".lock")
        except OSError:
            pass
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class Recorder:
    def __init__(self, video_dir, spec, fps: int = 20):
        self.dir = Path(video_dir)
        self.spec = spec
        self.stem = stem(spec)
        # out of videos/ itself, so that videos/*.mp4 are finished videos only
        self.tmp = self.dir / ".partial" / f"{self.stem}.mp4"
        self.fps = fps
        self._writer = None
        self._shape = None
        self.frames = 0
        self.lost: str | None = None  # why this video is lost, once it is
        try:
            self.tmp.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            self.lost = f"cannot create {self.dir} ({e.strerror})"

    def add(self, images: dict) -> None:
        if self.lost:
            return
        try:
            import cv2

            frame = np.concatenate([images[k] for k in ("agentview", "wrist") if k in images],
                                   axis=1)
            if self._writer is None:
                self._shape = frame.shape
                h, w = frame.shape[:2]
                self.tmp.parent.mkdir(parents=True, exist_ok=True)
                self._writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"),
                                               self.fps, (w, h))
                if not self._writer.isOpened():
                    self.lost = f"OpenCV cannot open {self.tmp} for writing"
                    return
            if frame.shape != self._shape:  # OpenCV would drop it without a word
                self.lost = f"frame {self.frames} is {frame.shape}, not {self._shape}"
                return
            self._writer.write(np.ascontiguousarray(frame[:, :, ::-1]))
            self.frames += 1
        except Exception as e:  # noqa: BLE001 - a side output never fails the episode
            self.lost = f"{type(e).__name__}: {e}"

    def close(self, success: bool) -> str | None:
        """Finish the video under its outcome's name; returns why it was lost, or None."""
        if self._writer is None and not self.lost:
            return None
        try:
            if self._writer is not None:
                self._writer.release()
            if self.lost:
                return self.lost
            import cv2

            # the encoder drops a write it cannot make (a full disk) without a word: the file
            # must hold every frame it was given, read back from its index
            cap = cv2.VideoCapture(str(self.tmp))
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
            cap.release()
            if n != self.frames:
                self.lost = (f"{self.tmp.name} holds {n} of its {self.frames} frames (disk "
                             "full?)")
                return self.lost
            with open(self.tmp, "rb+") as f:  # on disk before the name says it is done
                os.fsync(f.fileno())
            os.replace(self.tmp, self.dir / video_name(self.spec, success))
            return None
        except OSError as e:
            self.lost = f"{type(e).__name__}: {e}"
            return self.lost
        finally:
            _drop_other_outcome(self.dir, self.spec, success)
            if self.lost:
                self._discard()

    def abort(self) -> None:
        if self._writer is not None:
            try:
                self._writer.release()
            except Exception:  # noqa: BLE001
                pass
        self._discard()

    def _discard(self) -> None:
        try:
            self.tmp.unlink(missing_ok=True)
        except OSError:
            pass
