"""Rerun recordings: ``bench run ... --record rerun`` writes ``recordings/<episode_key>.rrd``.

One recording per episode, from its own ``rr.RecordingStream`` (never rerun's global one), on
one timeline, ``step``: the env step (0 the reset, then every step, the wait steps included).
Entities (docs/traces.md):

- ``camera/agentview``, ``camera/wrist``: the images the policy saw at each query, after the
  perturbations (JPEG; rendered for the recording also where the policy reads none);
- ``action`` (7 series), ``proprio/eef_pos``, ``proprio/eef_quat``, ``proprio/gripper_qpos``,
  ``proprio/joint_pos``, ``goal/predicates`` (each predicate 0 or 1), ``goal/fraction``,
  ``done``: per step;
- ``policy/chunk`` (a [k, 7] tensor) and ``policy/latency_s``: per query;
- static: ``episode`` (the spec and the outcome, JSON) and ``perturbations`` (their realised
  parameters, JSON).

It is a side output written as a trace is (``bench.sim.traces``): under ``.partial``, fsynced,
renamed; a failure flags the row ``recording_lost``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

RECORDINGS = "recordings"
APPLICATION_ID = "libero-bench"
CAMERAS = ("agentview", "wrist")
JPEG_QUALITY = 90
ACTION_NAMES = ["x", "y", "z", "rx", "ry", "rz", "gripper"]
PROPRIO_NAMES = {"eef_pos": ["x", "y", "z"], "eef_quat": ["qx", "qy", "qz", "qw"],
                 "gripper_qpos": ["left", "right"],
                 "joint_pos": [f"joint{i}" for i in range(1, 8)]}


def recording_name(key: str) -> str:
    return f"{key}.rrd"


class Recording:
    """The camera frames of one episode as it runs (JPEG-encoded at once, so an episode holds
    kilobytes, not raw frames), and the .rrd written from them and its trace once it ends."""

    def __init__(self, recording_dir, spec):
        import cv2  # noqa: F401 - the encoder: missing, the recording is lost from the start
        import rerun  # noqa: F401

        self.dir = Path(recording_dir)
        self.spec = spec
        self.frames: list[tuple[int, str, bytes]] = []  # (step, camera, jpeg)
        self.lost: str | None = None

    def frame(self, t: int, images: dict) -> None:
        import cv2

        for cam in CAMERAS:
            if cam in images:
                ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(images[cam][:, :, ::-1]),
                                       [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                if not ok:
                    raise RuntimeError(f"OpenCV cannot encode the {cam} image at step {t}")
                self.frames.append((int(t), cam, buf.tobytes()))

    @property
    def tmp(self) -> Path:
        return self.dir / ".partial" / recording_name(self.spec.episode_key)

    def write(self, arrays: dict, outcome: dict, realised: str) -> str | None:
        """Write the .rrd (by way of .partial, fsynced, renamed); returns why it was lost."""
        tmp = self.tmp
        try:
            tmp.parent.mkdir(parents=True, exist_ok=True)
            tmp.unlink(missing_ok=True)
            self._write(tmp, arrays, outcome, realised)
            with open(tmp, "rb+") as f:  # on disk before the name says it is done
                os.fsync(f.fileno())
            os.replace(tmp, self.dir / recording_name(self.spec.episode_key))
            return None
        except Exception as e:  # noqa: BLE001 - a side output never fails the episode
            self.abort()
            return f"{type(e).__name__}: {e}"

    def _write(self, path: Path, a: dict, outcome: dict, realised: str) -> None:
        import rerun as rr

        rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.spec.episode_key,
                                 send_properties=False)
        rec.set_log_time_enabled(False)  # the env step is the timeline, the file a function of it
        rec.save(str(path))
        try:
            t = len(a["action"])
            steps = np.arange(1, t + 1)
            states = np.arange(0, t + 1)
            col = rec.send_columns

            def series(entity: str, times, values, names=None) -> None:
                if names:
                    rec.log(entity, rr.SeriesLines(names=names), static=True)
                if len(times):
                    col(entity, indexes=[rr.TimeColumn("step", sequence=times)],
                        columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))

            series("action", steps, a["action"], ACTION_NAMES)
            series("done", steps, a["done"].astype(np.float64))
            for name, names in PROPRIO_NAMES.items():
                series(f"proprio/{name}", states, a[name], names)
            goal_names = [str(x) for x in a["goal_names"]]
            if goal_names:
                series("goal/predicates", states, a["goal"].astype(np.float64), goal_names)
                series("goal/fraction", states, a["goal"].mean(axis=1))
            series("policy/latency_s", a["query_step"], a["latency_s"])
            off = a["chunk_offsets"]
            for q, qt in enumerate(a["query_step"]):
                rec.set_time("step", sequence=int(qt))
                rec.log("policy/chunk", rr.Tensor(a["chunk_actions"][off[q]:off[q + 1]],
                                                  dim_names=["row", "action"]))
            for qt, cam, jpeg in self.frames:
                rec.set_time("step", sequence=qt)
                rec.log(f"camera/{cam}", rr.EncodedImage(contents=jpeg,
                                                         media_type="image/jpeg"))
            s = self.spec
            episode = {"episode_key": s.episode_key, "suite": s.suite,
                       "task_suite": s.task_suite, "task_id": s.task_id,
                       "task_name": s.task_name, "init_state": s.init_state, "seed": s.seed,
                       "dimension": s.dimension, "policy": s.policy,
                       "instruction": outcome.get("instruction", s.instruction),
                       "max_steps": s.max_steps, "wait_steps": s.wait_steps,
                       "replan_steps": s.replan_steps, "success": int(outcome.get("success") or 0),
                       "steps": outcome.get("steps"), "end_reason": outcome.get("end_reason"),
                       "goal_final": outcome.get("goal_final"),
                       "goal_held": outcome.get("goal_held")}
            rec.log("episode", rr.TextDocument(json.dumps(episode, indent=1, default=str),
                                               media_type="text/plain"), static=True)
            try:
                pert = json.dumps(json.loads(realised), indent=1) if realised else "{}"
            except ValueError:
                pert = str(realised)
            rec.log("perturbations", rr.TextDocument(pert, media_type="text/plain"),
                    static=True)
            rec.flush()
        finally:
            rec.disconnect()

    def abort(self) -> None:
        for p in (self.tmp, self.dir / recording_name(self.spec.episode_key)):
            try:
                p.unlink(missing_ok=True)
            except OSError:
                pass


def entities(path) -> dict[str, dict]:
    """What a recording holds, read back with rerun's own reader: per entity path, the rows
    logged on the ``step`` timeline (``rows``), their distinct steps (``steps``) and whether
    it is static."""
    from rerun.chunk import RrdReader

    out: dict[str, dict] = {}
    for c in RrdReader(str(path)).stream():
        e = out.setdefault(c.entity_path, {"rows": 0, "steps": set(), "static": False})
        if c.is_static:
            e["static"] = True
            continue
        e["rows"] += c.num_rows
        if "step" in c.timeline_names:
            rb = c.to_record_batch()
            e["steps"].update(int(x) for x in rb.column("step").to_pylist())
    return out
