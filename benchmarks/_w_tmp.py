import sys, time, tempfile
sys.path.insert(0,'.')

def main():
    from benchmarks.throughput import scenarios
    from bench.plan import RunConfig, plan
    from bench.runner import ExecOptions, run
    from bench.results import read_rows
    from pathlib import Path
    name = sys.argv[1]; E = int(sys.argv[2])
    t00 = time.time()
    scn = scenarios("benchmarks.throughput:VisionScripted", 0, E)[name]
    cfg = RunConfig(**scn["config"])
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter(); t0w = time.time()
        run(cfg, ExecOptions(out=d, workers=1, quiet=True)); wall = time.perf_counter() - t0
        rows = read_rows(Path(d) / "episodes.csv")
    import datetime
    fin = [datetime.datetime.fromisoformat(r["finished_at"]).timestamp() for r in rows]
    print(name, "wall", round(wall, 1), "sum ep", round(sum(float(r["wall_s"]) for r in rows), 1),
          "first row at", round(fin[0] - t0w, 1), "first ep wall", rows[0]["wall_s"], "last row at", round(fin[-1] - t0w, 1))
    print([(r["task_id"], r["wall_s"], r["steps"]) for r in rows])

if __name__ == "__main__":
    main()
