"""Workers on a machine with several GPUs: each local worker is given one (as its CUDA device 0
and its EGL device), the least used, so `--workers 8 --policy dreamwam` does not load eight
models onto the first GPU; a node's Ray env actors claim its GPUs in turn. Only where that is
safe: EGL must render on each of those GPUs, and the GPUs must be of one model (one renderer
per run). This machine has no GPU: the pool comes from CUDA_VISIBLE_DEVICES or a stand-in
driver listing, and the real worker processes report what they were given."""

import os

import pytest

from bench.sim.render import claim_device, gpu_ids, gpu_models, least_loaded, spread_gpus


def driver_listing(root, models):
    for i, m in enumerate(models):
        d = root / f"0000:{0x18 + i:02x}:00.0"
        d.mkdir(parents=True)
        (d / "information").write_text(f"Model: \t\t {m}\nIRQ:   \t\t 42\n")
    return str(root)


def test_the_gpu_pool_and_when_it_is_spread(tmp_path):
    proc = driver_listing(tmp_path / "gpus", ["NVIDIA H100 80GB HBM3"] * 3)
    assert gpu_ids({}, proc) == ["0", "1", "2"]  # what the NVIDIA driver lists
    assert gpu_models(proc) == ["NVIDIA H100 80GB HBM3"] * 3
    assert gpu_ids({}, str(tmp_path / "none")) == [] and gpu_models(str(tmp_path / "none")) == []
    assert gpu_ids({"CUDA_VISIBLE_DEVICES": "3, 5"}, proc) == ["3", "5"]
    assert gpu_ids({"CUDA_VISIBLE_DEVICES": ""}, proc) == []
    assert gpu_ids({"CUDA_VISIBLE_DEVICES": "-1"}, proc) == []
    assert gpu_ids({"CUDA_VISIBLE_DEVICES": "0,-1,1"}, proc) == ["0"]  # as CUDA reads it
    h100 = ["NVIDIA H100 80GB HBM3"] * 2
    assert spread_gpus(["0", "1"], {}, models=h100, egl="nn") == (["0", "1"], "")
    assert spread_gpus(["0", "1"], {}, models=h100, egl="nn-") == (["0", "1"], "")
    assert spread_gpus(["0", "1"], {}, egl=None, backend="osmesa") == (["0", "1"], "")
    assert spread_gpus(["0"], {}, egl="nn") == ([], "")  # one GPU: nothing to spread
    refused = {
        "MUJOCO_EGL_DEVICE_ID is set": spread_gpus(["0", "1"], {"MUJOCO_EGL_DEVICE_ID": "1"},
                                                   egl="nn"),
        "--device cuda:1 names one GPU": spread_gpus(["0", "1"], {}, device="cuda:1", egl="nn"),
        "by UUID or MIG id": spread_gpus(["GPU-8f3e", "GPU-11aa"], {}, egl="nn"),
        "different models": spread_gpus(["0", "1"], {}, models=["NVIDIA A100", "NVIDIA H100"],
                                        egl="nn"),
        # an NVIDIA driver, but EGL on Mesa (a container without the graphics capability)
        "EGL renders on 0 NVIDIA GPU(s) of its 1 device(s)": spread_gpus(["0", "1"], {},
                                                                        egl="-"),
        "EGL renders on 1 NVIDIA GPU(s)": spread_gpus(["0", "1"], {}, egl="n-"),
        "could not be asked": spread_gpus(["0", "1"], {}, egl=None),
    }
    for why, got in refused.items():
        assert got[0] == [] and why in got[1], (why, got)
    assert least_loaded(["0", "1", "2"], ["0", "1", "0"]) == "2"
    assert least_loaded(["0", "1"], ["1"]) == "0"


def test_this_machines_egl_is_asked(monkeypatch):
    """The real probe on this machine's EGL. Here that is Mesa's software device: two GPUs
    named in CUDA_VISIBLE_DEVICES would make worker 1 ask robosuite for EGL device 1, which
    does not exist, so nothing is spread and the run renders as before. (On a machine whose
    EGL lists NVIDIA GPUs the split follows what it lists.)"""
    from bench.sim.render import egl_devices, local_gpu_split

    devices = egl_devices()
    assert devices is not None and set(devices) <= {"n", "-"}, devices
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID", raising=False)
    got = local_gpu_split("egl")
    assert got == spread_gpus(["0", "1"], {}, models=gpu_models(), egl=devices)
    if devices.count("n") < 2:  # as on this machine
        assert got[0] == [] and f"NVIDIA GPU(s) of its {len(devices)} device(s)" in got[1]


def test_workers_are_spread_over_the_gpus_and_a_replacement_takes_the_free_one(
        tmp_path, monkeypatch, capsys):
    """Under a renderer that does not read CUDA_VISIBLE_DEVICES (here: the executor is told
    OSMesa), the real worker processes are each given one GPU of the pool."""
    from bench.suites.config import RunConfig
    from bench.execution.rundir import RunDir
    from bench.execution.base import ExecOptions, Summary
    from bench.execution.local import LocalExecutor

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,6")
    monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID", raising=False)
    cfg = RunConfig(policy="tests.faulty:SeesGpusPolicy", suite="libero_goal", tasks=(2,),
                    episodes_per_task=1)
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    ex = LocalExecutor(cfg, ExecOptions(out=str(tmp_path / "r"), workers=3, quiet=True), rd,
                       Summary(planned=1, skipped=0), "osmesa")
    assert "the workers are spread over GPUs 4,6" in capsys.readouterr().err

    def seen(wid):
        kind, _, info = ex.workers[wid]["conn"].recv()
        assert kind == "ready", info
        return info["policy"]["config"]["seen_cuda_visible_devices"]

    try:
        for _ in range(3):
            ex.spawn()
        assert [seen(w) for w in range(3)] == ["4", "6", "4"]
        lost = ex.workers.pop(1)  # the worker on GPU 6 is lost
        lost["inbox"].put(None)
        lost["proc"].join(60)
        ex.spawn()
        assert seen(3) == "6"
    finally:
        for w in ex.workers.values():
            w["inbox"].put(None)
            w["proc"].join(60)
        rd.close()
    assert os.environ["CUDA_VISIBLE_DEVICES"] == "4,6"  # this process's view is unchanged


def test_no_spreading_without_several_gpus_or_for_ray(tmp_path, monkeypatch, capsys):
    from bench.suites.config import RunConfig
    from bench.execution.ray_executor import RayExecutor
    from bench.execution.rundir import RunDir
    from bench.execution.base import ExecOptions, Summary
    from bench.execution.local import LocalExecutor

    cfg = RunConfig(policy="random", suite="libero_goal", tasks=(2,), episodes_per_task=1)
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    opts = ExecOptions(out=str(tmp_path / "r"), workers=2, quiet=True)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    monkeypatch.setenv("MUJOCO_EGL_DEVICE_ID", "0")
    ex = LocalExecutor(cfg, opts, rd, Summary(planned=1, skipped=0), "osmesa")
    assert ex.gpus == [] and "share the GPUs as they are (MUJOCO_EGL_DEVICE_ID is set)" in \
        capsys.readouterr().err
    monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID")
    assert RayExecutor(cfg, opts, rd, Summary(planned=1, skipped=0), "osmesa").gpus == []
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert LocalExecutor(cfg, opts, rd, Summary(planned=1, skipped=0), "osmesa").gpus == []
    rd.close()


def test_a_nodes_processes_claim_its_gpus_in_turn(tmp_path):
    """Ray env actors on one node, in whatever order Ray placed and replaced them: each claims
    the EGL device the fewest live ones hold; a claim ends with its process."""
    import subprocess
    import sys

    where = str(tmp_path / "claims")
    code = ("import sys, time; from bench.sim.render import claim_device; "
            f"print(claim_device([0, 2], {where!r}), flush=True); sys.stdin.read()")
    procs = []

    def start():
        p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, cwd=os.getcwd())
        procs.append(p)
        return int(p.stdout.readline())

    def end(i):
        procs[i].stdin.close()
        procs[i].wait(30)

    try:
        assert [start() for _ in range(3)] == [0, 2, 0]  # procs 0, 1, 2
        end(1)  # the process on device 2 ends
        assert start() == 2  # proc 3
        assert start() == 2  # proc 4: device 0 is held twice, device 2 once
        for i in (0, 3, 4):
            end(i)  # left: proc 2, on device 0 (its rank 1); rank 0 of both is free
        assert start() == 2  # the least held device, not the lowest free rank
    finally:
        for p in procs:
            if p.poll() is None:
                p.stdin.close()
                p.wait(30)
    assert claim_device([1], where) == 1  # this process too
    ro = tmp_path / "read_only"
    ro.mkdir()
    ro.chmod(0o500)
    if os.access(ro, os.W_OK):  # root writes anyway: a path under a file cannot be made
        ro = tmp_path / "a_file"
        ro.write_text("")
    assert claim_device([2, 3], str(ro / "claims")) == 2  # no claim possible: the first


def test_ray_env_actors_render_on_device_0_without_several_nvidia_egl_devices(tmp_path,
                                                                             monkeypatch):
    """Stand-ins for a node's driver listing and EGL probe; whatever this machine has."""
    import tempfile

    import bench.sim.render as render

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    nodes = [([], [], ""),  # no NVIDIA driver
             (["0", "1"], ["NVIDIA H100"] * 2, "n-"),  # EGL renders on one of the two
             (["0", "1"], ["NVIDIA H100"] * 2, "-")]  # EGL on Mesa only
    for ids, models, egl in nodes:
        monkeypatch.setattr(render, "gpu_ids", lambda environ=None, proc=None, v=ids: v)
        monkeypatch.setattr(render, "gpu_models", lambda proc=None, v=models: v)
        monkeypatch.setattr(render, "egl_devices", lambda v=egl: v)
        monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID", raising=False)
        render._egl_device("egl", True)
        assert os.environ["MUJOCO_EGL_DEVICE_ID"] == "0", (ids, egl)
    monkeypatch.setenv("MUJOCO_EGL_DEVICE_ID", "1")  # the user's choice wins
    render._egl_device("egl", True)
    assert os.environ["MUJOCO_EGL_DEVICE_ID"] == "1"


def test_ray_env_actors_claim_the_nvidia_egl_devices(tmp_path, monkeypatch):
    """The wiring of the above, with stand-ins for a node's driver listing and EGL probe: two
    H100s, and Mesa's software device between them in EGL's list."""
    import tempfile

    import bench.sim.render as render

    monkeypatch.setattr(render, "gpu_ids", lambda environ=None, proc=None: ["0", "1"])
    monkeypatch.setattr(render, "gpu_models", lambda proc=None: ["NVIDIA H100"] * 2)
    monkeypatch.setattr(render, "egl_devices", lambda: "n-n")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    got = []
    for _ in range(3):
        monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID", raising=False)
        render._egl_device("egl", True)
        got.append(os.environ["MUJOCO_EGL_DEVICE_ID"])
    assert got == ["0", "2", "0"]
    monkeypatch.setattr(render, "gpu_models", lambda proc=None: ["NVIDIA H100", "NVIDIA A100"])
    monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID")
    render._egl_device("egl", True)  # two models: one renderer for all, device 0
    assert os.environ["MUJOCO_EGL_DEVICE_ID"] == "0"
