"""Local workers on a machine with several GPUs: each worker is given one (as its CUDA device 0
and its EGL device), the least used, so `--workers 8 --policy dreamwam` does not load eight
models onto the first GPU. This machine has no GPU: the pool comes from CUDA_VISIBLE_DEVICES,
and the real worker processes report what they were given."""

import os

from bench.render import gpu_ids, least_loaded, spread_gpus


def test_the_gpu_pool(tmp_path):
    proc = tmp_path / "gpus"
    proc.mkdir()
    for bus in ("0000:18:00.0", "0000:2a:00.0", "0000:3b:00.0"):
        (proc / bus).mkdir()
    assert gpu_ids({}, str(proc)) == ["0", "1", "2"]  # what the NVIDIA driver lists
    assert gpu_ids({}, str(tmp_path / "none")) == []  # no driver
    assert gpu_ids({"CUDA_VISIBLE_DEVICES": "3, 5"}, str(proc)) == ["3", "5"]
    assert gpu_ids({"CUDA_VISIBLE_DEVICES": ""}, str(proc)) == []
    assert gpu_ids({"CUDA_VISIBLE_DEVICES": "-1"}, str(proc)) == []
    assert spread_gpus(["0", "1"], {}) == (["0", "1"], "")
    assert spread_gpus(["0"], {}) == ([], "")  # one GPU: nothing to spread
    assert spread_gpus(["0", "1"], {"MUJOCO_EGL_DEVICE_ID": "1"}) == (
        [], "MUJOCO_EGL_DEVICE_ID is set")
    assert spread_gpus(["0", "1"], {}, device="cuda:1") == ([], "--device cuda:1 names one GPU")
    assert spread_gpus(["GPU-8f3e", "GPU-11aa"], {})[0] == []
    assert least_loaded(["0", "1", "2"], ["0", "1", "0"]) == "2"
    assert least_loaded(["0", "1"], ["1"]) == "0"


def test_workers_are_spread_over_the_gpus_and_a_replacement_takes_the_free_one(
        tmp_path, monkeypatch, capsys):
    from bench.plan import RunConfig
    from bench.results import RunDir
    from bench.runner import ExecOptions, LocalExecutor, Summary

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,6")
    monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID", raising=False)
    cfg = RunConfig(policy="tests.faulty:SeesGpusPolicy", suite="libero_goal", tasks=(2,),
                    episodes_per_task=1)
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    ex = LocalExecutor(cfg, ExecOptions(out=str(tmp_path / "r"), workers=3, quiet=True), rd,
                       Summary(planned=1, skipped=0), os.environ.get("MUJOCO_GL", "egl"))
    assert "3 workers spread over GPUs 4,6" in capsys.readouterr().err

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
    from bench.plan import RunConfig
    from bench.ray_executor import RayExecutor
    from bench.results import RunDir
    from bench.runner import ExecOptions, LocalExecutor, Summary

    cfg = RunConfig(policy="random", suite="libero_goal", tasks=(2,), episodes_per_task=1)
    rd = RunDir(tmp_path / "r")
    rd.open({"a": 1}, {})
    opts = ExecOptions(out=str(tmp_path / "r"), workers=2, quiet=True)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    monkeypatch.setenv("MUJOCO_EGL_DEVICE_ID", "0")
    ex = LocalExecutor(cfg, opts, rd, Summary(planned=1, skipped=0), "egl")
    assert ex.gpus == [] and "share the GPUs as they are (MUJOCO_EGL_DEVICE_ID is set)" in \
        capsys.readouterr().err
    monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID")
    assert RayExecutor(cfg, opts, rd, Summary(planned=1, skipped=0), "egl").gpus == []
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert LocalExecutor(cfg, opts, rd, Summary(planned=1, skipped=0), "egl").gpus == []
    rd.close()


def test_ray_env_actors_of_a_node_render_on_its_gpus_in_turn(tmp_path, monkeypatch):
    """A Ray env actor holds no GPU (CUDA_VISIBLE_DEVICES is empty): env actor i renders on EGL
    device i mod (the node's GPUs), not every one on the first."""
    import bench.render as render

    proc = tmp_path / "gpus"
    for bus in ("0000:18:00.0", "0000:2a:00.0"):
        (proc / bus).mkdir(parents=True)
    monkeypatch.setattr(render, "NVIDIA_PROC", str(proc))
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    got = []
    for slot in (0, 1, 2, 3, None):
        monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID", raising=False)
        render._egl_device("egl", slot)
        got.append(os.environ["MUJOCO_EGL_DEVICE_ID"])
    assert got == ["0", "1", "0", "1", "0"]
    monkeypatch.setenv("MUJOCO_EGL_DEVICE_ID", "1")  # the user's choice wins
    render._egl_device("egl", 0)
    assert os.environ["MUJOCO_EGL_DEVICE_ID"] == "1"
    monkeypatch.setattr(render, "NVIDIA_PROC", str(tmp_path / "none"))  # no GPU: device 0
    monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID")
    render._egl_device("egl", 5)
    assert os.environ["MUJOCO_EGL_DEVICE_ID"] == "0"
