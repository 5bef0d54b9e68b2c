# Dask configuration of a worker machine for tankd (DASK_CONFIG=/opt/tankd/deploy/dask, as in
# deploy/tankd-worker.service): the same as tankd's local cluster gives its workers
# (daemon/cluster.py, worker_config; a test keeps the two equal).
distributed:
  worker:
    profile:
      # Dask's sampling profiler takes a share of each worker's core from the runs
      enabled: false
  nanny:
    pre-spawn-environ:
      # keep the heap a worker grew to: Dask's default (65536) hands every freed temporary
      # back to the kernel, and each task faults it in again
      MALLOC_TRIM_THRESHOLD_: 268435456
      MALLOC_MMAP_THRESHOLD_: 268435456
      OMP_NUM_THREADS: 1
      MKL_NUM_THREADS: 1
      OPENBLAS_NUM_THREADS: 1
