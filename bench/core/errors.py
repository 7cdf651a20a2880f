"""The small exception tree the CLI turns into one line and an exit code."""

from __future__ import annotations


class BenchError(Exception):
    """A user-facing error: the message names the problem and the fix."""

    exit_code = 2


class DependencyNotInstalled(BenchError):
    """An optional package or system library is missing."""


class Interrupted(BenchError):
    """Ctrl-C before this start wrote anything: nothing is saved, so no resume is promised."""

    exit_code = 130


class SpecMismatch(BenchError):
    """A run dir, manifest or config does not match what was asked for."""


class EpisodeError(Exception):
    """An infrastructure failure inside one episode; never a policy failure.

    ``phase`` says where it happened: env_build, reset, perturb, policy, step, render, worker, timeout.
    """

    def __init__(self, phase: str, message: str):
        super().__init__(f"{phase}: {message}")
        self.phase = phase
        self.message = message


class PolicyActorLost(BaseException):
    """The shared Ray policy actor an env actor calls is gone (its node died, it crashed).

    Neither this episode's failure nor one the env actor can get past, so it is a BaseException:
    no per-phase handler turns it into an error row that would burn the episode's retries. The
    env actor reports it to the driver, which restarts the policy actor and the env actor.
    """


class RunStopped(BaseException):
    """The run cannot go on: every later episode would fail the same way (the server behind a
    remote policy's URL was replaced by another model). A BaseException for the reason
    PolicyActorLost is one: no per-episode handler may turn it into an error row. The worker
    reports it and ``bench run`` stops with its message, keeping the rows so far."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message
