"""A bounded storm against one `bench serve` on loopback: 100,000 random and mutated frames and
200 concurrent connections (idle ones, ones that never read, ones that send one huge frame),
while an honest client in its own process measures its round trips. The server must stay up,
answer every frame, keep the honest round trip under RTT_BOUND_MS and its peak memory under
RSS_BOUND_MB. The figures are printed (pytest -s) for docs/security.md.

Reproduce: .venv/bin/python -m pytest -q -s -p no:cacheprovider -n 0 tests/test_serve_fuzz.py"""

from __future__ import annotations

import json
import os
import random
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from policies import codec  # noqa: E402
from tests.standins.serving import RawPeer, ServeProcess, rss_mb, ws_frame  # noqa: E402

FUZZ_FRAMES, FUZZ_CONNS, CHUNK = 100_000, 4, 250
#: frames a second from all fuzzers together: the storm lasts FUZZ_FRAMES / FUZZ_RATE s, and the
#: server keeps some headroom on a 2-core machine that runs other tests too
FUZZ_RATE = 2_500
IDLE, NEVER_READ, HUGE = 150, 30, 15  # with the fuzzers and the honest client: 200 connections
NEVER_READ_FRAMES = 200
#: the never-readers and the huge frames come one after another, this far apart
NEVER_READ_EVERY_S, HUGE_EVERY_S = 1.0, 2.0
#: the honest client's round trip during the storm: 99% of them under RTT_BOUND_MS, every one
#: under RTT_CEILING_MS (on a 2-core box that also runs the rest of the suite, the scheduler
#: alone can hold a process off the CPU for tens of ms; the figures print both)
RTT_BOUND_MS, RTT_CEILING_MS = 100, 250
#: the server's peak resident memory (VmHWM) over the whole test: ~50 MiB at rest, plus what a
#: huge frame in flight holds (up to ~3x its 16 MiB while websockets reads, unmasks and hands it
#: over; LargeFrameGate lets one connection at a time read one); measured ~225 MiB
RSS_BOUND_MB = 512
#: the whole storm (40 s at FUZZ_RATE), with room for a slow machine, inside a minute in all
STORM_S = 55
#: the storm's threads run at this niceness: on a deployment the attackers' load comes from
#: other machines, so it must not take the server's or the honest client's CPU here either
STORM_NICE = 10


def nice(fn):
    """``fn`` in a thread lowered to STORM_NICE (Linux: niceness is per thread)."""
    def run(*args):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), STORM_NICE)
        except OSError:
            pass
        return fn(*args)
    return run


def observation(rng: random.Random) -> dict:
    size = rng.choice((4, 8, 16))
    return {"observation/image": np.full((size, size, 3), rng.randrange(256), np.uint8),
            "observation/wrist_image": np.zeros((size, size, 3), np.uint8),
            "observation/state": np.array([rng.uniform(-1, 1) for _ in range(8)]),
            "prompt": rng.choice(("pick up the bowl", "", "x" * 300, "\u00e9\u4e2d"))}


WRONG = ["str", 1, None, [1, 2], {"a": 1}, b"bytes", True, 1.5, -1, 2 ** 63, [[]] * 10]
HUGE_HEADERS = [b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xdb\xff\xff\xff\xff",
                b"\xc6\xff\xff\xff\xff", b"\xc9\xff\xff\xff\xff\x01", b"\xdc\xff\xff",
                b"\xde\xff\xff", b"\xc5\xff\xff", b"\xda\xff\xff"]


def mutant(rng: random.Random, bases: list[bytes]) -> tuple[int, bytes]:
    """(opcode, payload) of one fuzz frame; every one is answered by exactly one frame."""
    base = rng.choice(bases)
    kind = rng.randrange(12)
    if kind == 0:
        return 2, base  # valid
    if kind == 1:
        return 2, base[:rng.randrange(len(base))]  # truncated
    if kind in (2, 3):  # bit flips
        b = bytearray(base)
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return 2, bytes(b)
    if kind == 4:  # a splice of random bytes
        i, j = sorted(rng.randrange(len(base)) for _ in range(2))
        return 2, base[:i] + rng.randbytes(rng.randrange(1, 64)) + base[j:]
    if kind == 5:  # wrong types
        obs = observation(rng)
        obs[rng.choice(list(obs) + ["eef_pos", "joint_pos", "state"])] = rng.choice(WRONG)
        return 2, msgpack.packb(obs, default=lambda o: o.tolist(), use_bin_type=True)
    if kind == 6:  # deep nesting
        depth = rng.choice((100, 600, 2000, 20_000))
        return 2, rng.choice((b"\x91", b"\x81\xa1a")) * depth + b"\xc0"
    if kind == 7:  # huge declared lengths, alone or inside an observation
        head = rng.choice(HUGE_HEADERS) + rng.randbytes(rng.randrange(8))
        return 2, head if rng.random() < 0.5 else base[:len(base) // 2] + head
    if kind == 8:  # an array that claims more than its bytes can hold
        dims = [rng.choice((2 ** 31, 2 ** 40, 10 ** 6, -1, 0)) for _ in range(rng.randint(1, 4))]
        return 2, msgpack.packb({"observation/image": {b"__ndarray__": True, b"data": b"\0" * 8,
                                                       b"dtype": "|u1", b"shape": dims}})
    if kind == 9:  # many small containers
        return 2, msgpack.packb(rng.choice(([[0] * 1000] * 20, [{}] * 1025, {"k": [[]] * 2000})))
    if kind == 10:  # a valid UTF-8 text frame
        return 1, rng.choice(("hello", "{}", "\u00e9" * rng.randrange(100)))
    return 2, rng.randbytes(rng.randrange(1, 200))  # random bytes


def fuzz(port: int, n: int, seed: int, stats: dict) -> None:
    rng = random.Random(seed)
    bases = [codec.encode(observation(rng)) for _ in range(8)]
    peer = RawPeer(port, timeout=30)
    assert peer.status == 101 and peer.read_messages(1)[0][0] == 2  # the metadata frame
    sent = answers = errors = 0
    start = time.monotonic()
    while sent < n:
        ahead = sent / (FUZZ_RATE / FUZZ_CONNS) - (time.monotonic() - start)
        if ahead > 0:
            time.sleep(ahead)
        k = min(CHUNK, n - sent)
        frames = [mutant(rng, bases) for _ in range(k)]
        peer.send(b"".join(ws_frame(p.encode() if op == 1 else p, op) for op, p in frames))
        sent += k
        replies = peer.read_messages(k)
        answers += sum(op == 2 for op, _ in replies)
        errors += sum(op == 1 for op, _ in replies)
        if len(replies) != k or any(op == 8 for op, _ in replies):
            stats.setdefault("broken", []).append((seed, sent, replies[-1:]))
            break
    with stats["lock"]:
        stats["fuzz_sent"] += sent
        stats["fuzz_actions"] += answers
        stats["fuzz_errors"] += errors
    peer.close()


def huge(port: int, i: int, stats: dict) -> None:
    """One huge frame: ~16M empty maps just under the limit, a 12 MiB bin, or a frame header
    that declares 2**40 bytes (websockets cuts it, 1009)."""
    time.sleep(1.5 + i * HUGE_EVERY_S)
    peer = stats["huge_peers"][i]
    kind = i % 3
    try:
        if kind == 0:
            peer.send(stats["bomb"])
        elif kind == 1:
            peer.send(stats["bin"])
        else:
            peer.send(ws_frame(b"", 2, length=1 << 40))
        reply = peer.read_messages(2)  # the metadata frame, then the answer
        ok = len(reply) == 2 and reply[1][0] == (1 if kind < 2 else 8)
    except OSError:
        ok = kind == 2  # cut while it sends: what a frame declared that big earns
    with stats["lock"]:
        stats["huge_ok"] += ok
        stats["huge_sent"] += 1


def test_a_storm_of_bad_frames_and_connections_leaves_the_server_up_and_fast(tmp_path):
    srv = ServeProcess("--policy", "tests.standins.serving:Instant", "--max-connections", "256",
                       log=tmp_path / "serve.log")
    pid = srv.proc.pid
    honest = None
    peers: list = []
    try:
        honest = subprocess.Popen([sys.executable, "-m", "tests.standins.serving", srv.url],
                                  cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  text=True)
        assert honest.stdout.readline().strip() == "ready"
        rest_mb = rss_mb(pid)
        stats = {"lock": threading.Lock(), "fuzz_sent": 0, "fuzz_actions": 0, "fuzz_errors": 0,
                 "huge_ok": 0, "huge_sent": 0}
        n = (16 << 20) - 64
        stats["bomb"] = ws_frame(b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n)
        stats["bin"] = ws_frame(msgpack.packb({"observation/image": b"\0" * (12 << 20)}))
        idle = [RawPeer(srv.port) for _ in range(IDLE)]
        never = [RawPeer(srv.port) for _ in range(NEVER_READ)]
        stats["huge_peers"] = [RawPeer(srv.port) for _ in range(HUGE)]
        peers = idle + never + stats["huge_peers"]
        assert all(p.status == 101 for p in peers)
        threads = [threading.Thread(target=nice(fuzz), name=f"fuzz{seed}", args=(
            srv.port, FUZZ_FRAMES // FUZZ_CONNS, seed, stats)) for seed in range(FUZZ_CONNS)]

        def never_read():
            for i, p in enumerate(never):
                time.sleep(NEVER_READ_EVERY_S)
                p.send(ws_frame(codec.encode(observation(random.Random(i)))) * NEVER_READ_FRAMES)

        threads.append(threading.Thread(target=nice(never_read), name="never-read"))
        threads += [threading.Thread(target=nice(huge), name=f"huge{i}", args=(srv.port, i, stats))
                    for i in range(HUGE)]
        t0 = time.monotonic()
        for t in threads:
            t.daemon = True
            t.start()
        time.sleep(1.0)  # the fuzzers connected: 200 connections open at once
        fds_in_storm = sum(1 for _ in Path(f"/proc/{pid}/fd").iterdir())
        for t in threads:
            t.join(max(1.0, STORM_S - (time.monotonic() - t0)))
        storm_s = time.monotonic() - t0
        out = json.loads(honest.communicate(timeout=30)[0].strip().splitlines()[-1])
        assert isinstance(out, list), out
        base, during, when = out
        slowest = sorted(zip(during, when), reverse=True)[:5]
        peak_mb = rss_mb(pid, "VmHWM")
        figures = {
            "frames": stats["fuzz_sent"] + NEVER_READ * NEVER_READ_FRAMES + stats["huge_sent"]
            + len(base) + len(during),
            "fuzz_frames": stats["fuzz_sent"], "fuzz_answered_actions": stats["fuzz_actions"],
            "fuzz_answered_errors": stats["fuzz_errors"], "huge_frames": stats["huge_sent"],
            "connections": IDLE + NEVER_READ + HUGE + FUZZ_CONNS + 1,
            "server_fds_in_storm": fds_in_storm, "storm_s": round(storm_s, 1),
            # the peers that answer no ping (idle, never-read, huge) are cut 30-40 s in
            "server_fds_at_end": sum(1 for _ in Path(f"/proc/{pid}/fd").iterdir()),
            "honest_round_trips": len(during),
            "honest_rtt_ms_rest_median": round(statistics.median(base), 2),
            "honest_rtt_ms_median": round(statistics.median(during), 2),
            "honest_rtt_ms_p99": round(sorted(during)[int(len(during) * 0.99)], 2),
            "honest_rtt_ms_max": round(max(during), 2),
            "slowest_at_s": [[round(ms), round(w - t0, 1)] for ms, w in slowest],
            "server_rss_mb_rest": round(rest_mb), "server_rss_mb_peak": round(peak_mb),
            "server_rss_mb_end": round(rss_mb(pid)), "cpus": len(os.sched_getaffinity(0))}
        print("\nstorm figures: " + json.dumps(figures))
        assert "broken" not in stats, stats["broken"]
        alive = [t.name for t in threads if t.is_alive()]
        assert not alive, f"the storm did not finish in {STORM_S} s: {alive} still at it"
        assert stats["fuzz_sent"] == FUZZ_FRAMES  # and each was answered (fuzz checks)
        assert stats["fuzz_actions"] > 0 and stats["huge_ok"] == HUGE, stats["huge_ok"]
        assert fds_in_storm >= 200, fds_in_storm
        assert len(during) >= 100 and figures["honest_rtt_ms_p99"] < RTT_BOUND_MS, figures
        assert max(during) < RTT_CEILING_MS, figures
        assert peak_mb < RSS_BOUND_MB, figures
        assert srv.proc.poll() is None
        log = srv.log.read_text()
        assert "Traceback" not in log and "failed" not in log, log[-3000:]
    finally:
        for p in peers:
            p.close()
        if honest is not None and honest.poll() is None:
            honest.kill()
            honest.wait(10)
        srv.stop()
