"""What runs inside a Ray cluster for ``--executor ray``: the env actor, the shared policy actor
and the proxy through which an env actor calls it.

They are plain classes here; the driver applies ``ray.remote`` to them (``remote_classes``) once
it has a cluster, so importing this module never imports Ray. Each actor reports its environment
fingerprint; the driver compares it with its own before any episode runs.
"""

from __future__ import annotations

import os
import tempfile

from bench.core.errors import PolicyActorLost, RunStopped
from bench.core.provenance import fingerprint
from bench.execution.ray_cluster import first_line


def remote_classes(ray):
    """The actor classes as Ray actors of this cluster: (EnvActor, PolicyActor)."""
    return ray.remote(EnvActor), ray.remote(PolicyActor)


class EnvActor:
    """A worker on a Ray node: its own GL context, scenes and (by default) its own policy."""

    def __init__(self, args, wid, policy_actor=None):
        os.environ.update(args.get("env", {}))
        from bench.execution.worker import Worker
        from bench.sim.render import setup_gl

        setup_gl(claim_gpu=True)
        policy = ActorPolicy(policy_actor, args["policy"]) if policy_actor else None
        # --video, traces, --record: written here, on this node, and sent to the driver with
        # the row (the writers make the folders; they are removed again once empty)
        self.folder = None
        self.sides = {}  # row key -> (folder on this node, file name of a key)
        if args.get("video_dir") or args.get("traces_dir") or args.get("record_dir"):
            from bench.sim.video import NodeFolder

            self.folder = NodeFolder(tempfile.gettempdir(), wid)
            self.folder.sweep()  # what actors killed mid-episode on this node left
        sub = {}
        for arg, name in (("traces_dir", "traces"), ("record_dir", "recordings")):
            if args.get(arg):
                sub[arg] = os.path.join(self.folder.path, name)
        if sub.get("traces_dir"):
            from bench.sim.traces import trace_name

            self.sides["_trace"] = (sub["traces_dir"], trace_name)
        if sub.get("record_dir"):
            from bench.sim.recording import recording_name

            self.sides["_recording"] = (sub["record_dir"], recording_name)
        self.worker = Worker(args["policy"], args["policy_config"], args["protocol"],
                             self.folder.path if args.get("video_dir") else None,
                             args.get("hard_reset", False),
                             args.get("render_every_step", False), wid, policy=policy,
                             traces_dir=sub.get("traces_dir"), record_dir=sub.get("record_dir"))

    def fingerprint(self):
        from bench.sim.render import gl_info

        return fingerprint(gl_info())

    def policy_identity(self):
        from bench.core.provenance import policy_identity

        p = self.worker.policy
        # a shared policy: described by its actor, where it loaded its files
        return p.identity() if isinstance(p, ActorPolicy) else policy_identity(p)

    def run_batch(self, items):
        """A generator: Ray streams each row to the driver as its episode ends, so an
        actor lost later in the batch costs only the episodes still running. It first says
        it has begun (the local worker's "start"): an actor that dies before that, dead or
        unreachable when it was handed the batch, ran nothing of it."""
        from bench.core.spec import EpisodeSpec

        yield {"batch_started": len(items)}
        specs = [(EpisodeSpec.from_dict(d), a) for d, a in items]
        by_key = {s.episode_key: s for s, _ in specs}
        try:
            for row in self.worker.iter_batch(specs):
                yield self.with_video(row, by_key[row["episode_key"]])
        except PolicyActorLost as e:  # the driver restarts the policy actor and this one
            yield {"policy_actor_lost": str(e)}
        except RunStopped as e:  # every later episode would fail the same way
            yield {"run_stopped": str(e)}

    def remove_folder(self):
        """At the end of a run, before the driver kills this actor (no exit hooks run)."""
        if self.folder:
            self.folder.remove()

    def with_video(self, row, spec):
        """The row, with its finished video's, trace's and recording's bytes (taken off this
        node) as "_video", "_trace" and "_recording"."""
        if not self.folder:
            return row
        try:
            return self._take_sides(self._take_video(row, spec), spec)
        finally:
            for folder, _ in self.sides.values():  # once empty (a batch-mate may be writing)
                for d in (os.path.join(folder, ".partial"), folder):
                    try:
                        os.rmdir(d)
                    except OSError:
                        break
            self.folder.tidy()

    def _take_sides(self, row, spec):
        """Traces and recordings, as ``_take_video`` takes the video."""
        if row["status"] != "ok":
            return row
        for field, (folder, name_of) in self.sides.items():
            flag = {"_trace": "trace_lost", "_recording": "recording_lost"}[field]
            if flag in row.get("flags", "").split(";"):
                continue
            path = os.path.join(folder, name_of(spec.episode_key))
            try:
                with open(path, "rb") as f:
                    data = f.read()
                os.unlink(path)
            except OSError as e:  # written, then gone: lost, as one that failed to write
                from bench.sim.traces import side_lost

                side_lost(row, {flag: f"{type(e).__name__}: {e}"})
                continue
            row = {**row, field: data}
        return row

    def _take_video(self, row, spec):
        if not self.worker.video_dir:
            return row
        if row["status"] != "ok" or "video_lost" in row.get("flags", ""):
            return row
        from pathlib import Path

        from bench.sim.video import video_name

        path = Path(self.folder.path) / video_name(spec, bool(int(row["success"])))
        try:
            data = path.read_bytes()
            path.unlink()
        except OSError as e:  # recorded, then gone: lost, as a video that failed to write
            self.worker.video_lost(row, e)
            return row
        return {**row, "_video": data}


class PolicyActor:
    """One policy shared by several env actors (``--ray-policy-actors``), on a GPU of its own
    where the cluster has GPUs: the layout for in-process WAMs."""

    def __init__(self, name, config):
        from policies import make_policy

        self.policy = make_policy(name, config)

    def call(self, method, *args):
        try:
            return getattr(self.policy, method)(*args)
        except RunStopped as e:  # a BaseException would end this actor: hand it over
            return _Stopped(e.message)

    def identity(self):
        from bench.core.provenance import policy_identity

        return policy_identity(self.policy)

    def fingerprint(self):
        from bench.sim.render import gl_info

        return fingerprint(gl_info())


class _Stopped:
    """A RunStopped raised inside a policy actor, carried back to the env actor as a value."""

    def __init__(self, message: str):
        self.message = message


class ActorPolicy:
    """A policy proxy inside an env actor: every call goes to a shared policy actor."""

    def __init__(self, actor, name):
        import ray

        from policies import policy_class

        self._ray, self._actor = ray, actor
        cls = policy_class(name)
        self.name, self.protocol, self.image_size = cls.name, cls.protocol, cls.image_size
        self.needs_images, self.batched = cls.needs_images, cls.batched

    def _call(self, method, *args):
        try:
            out = self._ray.get(self._actor.call.remote(method, *args))
        except self._ray.exceptions.RayActorError as e:
            raise PolicyActorLost(first_line(e)) from None
        if isinstance(out, _Stopped):  # raised in the policy actor: stop the run from here
            raise RunStopped(out.message)
        return out

    def reset(self, episode):
        return self._call("reset", episode)

    def act(self, obs):
        return self._call("act", obs)

    def act_batch(self, observations):
        return self._call("act_batch", observations)

    def metadata(self):
        return self._call("metadata")

    def identity(self):
        """bench.core.provenance.policy_identity taken in the policy actor: the checkpoint it
        names is fingerprinted on the node that loaded it (an env actor's node may not have the
        file)."""
        return self._ray.get(self._actor.identity.remote())

    def close(self):
        pass
