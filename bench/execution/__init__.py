"""Running a plan: ``runner.run(cfg, opts)`` opens the run dir, resumes what is left and hands it
to an executor.

- runner: plan, manifest, resume, the choice of executor
- base: ExecOptions, Summary, Progress and the Executor base (scheduling by scene, batches,
  retries, the one writer of rows)
- local: LocalExecutor, on spawned worker processes; ray_executor (with ray_actors and
  ray_cluster): RayExecutor, on Ray actors
- worker, episode: one worker's episodes, and the published episode loop
- rundir: RunDir, composed of locks (who may write), store (the files, never through a link)
  and guard (whether this start's config, environment and policy match the dir); rows: the
  row schema and the readers
"""
