# Dask configuration of a worker machine for tankd (DASK_CONFIG=/opt/tankd/deploy/dask, as in
# deploy/tankd-worker.service): the same as tankd's local cluster gives its workers
# (daemon/cluster.py, worker_config; a test keeps the two equal).
distributed:
  admin:
    # each wake-up of a server's event loop preempts a computing task: the tick measured
    # every second (Dask: 20 ms), the system polled every 5 s (Dask: 500 ms)
    tick:
      interval: 1s
    system-monitor:
      interval: 5s
  worker:
    profile:
      # Dask's sampling profiler takes a share of each worker's core from the runs
      enabled: false
    memory:
      # memory polled every second (Dask: 100 ms); a worker over its limit stops up to 1 s later
      monitor-interval: 1s
  nanny:
    pre-spawn-environ:
      # keep the heap a worker grew to: Dask's default (65536) hands every freed temporary
      # back to the kernel, and each task faults it in again
      MALLOC_TRIM_THRESHOLD_: 268435456
      MALLOC_MMAP_THRESHOLD_: 268435456
      OMP_NUM_THREADS: 1
      MKL_NUM_THREADS: 1
      OPENBLAS_NUM_THREADS: 1
