"""One executor interface for sweeps: local processes, or a Dask cluster (here a LocalCluster)."""

import os
import signal
import subprocess
import sys
import time

import pytest

from vehicle_sim.bench.offline.executors import DaskExecutor, ExecutorError, LocalExecutor, make_executor
from vehicle_sim.bench.studies.designs import Job, run_jobs
from vehicle_sim.plant.model import PlantOptions

OPTS = PlantOptions(sync=True, hold_temperatures_c=60.0)


def _jobs():
    return [Job(c, d, OPTS, duration_s=30.0) for c in ("nedc", "ftp75") for d in ("BM2", "BM13")]


def _key(m):
    return m["dsoc_pct"], m["switches"], m["min_dt_s"]


def _square(x):
    return x * x


def test_local_executor_serial_and_parallel_agree():
    assert sorted(LocalExecutor(1).map_unordered(_square, range(5))) == [0, 1, 4, 9, 16]
    assert sorted(LocalExecutor(2).map_unordered(_square, range(5))) == [0, 1, 4, 9, 16]


def test_a_sweep_on_a_dask_local_cluster_gives_the_local_numbers():
    pytest.importorskip("distributed")
    local = run_jobs(_jobs(), executor=LocalExecutor(1))
    ex = DaskExecutor(workers=2)
    seen = []
    dask = run_jobs(_jobs(), executor=ex, progress=lambda job, m: seen.append(job.design))
    assert set(dask) == set(local) and len(seen) == 4
    for k in local:
        assert _key(dask[k]) == _key(local[k])


def test_the_study_command_runs_on_dask(tmp_path, opener_process):
    pytest.importorskip("distributed")
    r = opener_process("study", "--cycles", "nedc", "--strategies", "BM2", "--duration", "20", "--executor", "dask",
                       "--jobs", "2", "--out", str(tmp_path / "s"), "--no-figures", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "Dask LocalCluster of 2 workers" in r.stderr
    assert (tmp_path / "s" / "results.csv").exists()


def test_executor_errors_are_one_line(one_line_error, opener):
    with pytest.raises(ExecutorError, match="unknown executor"):
        make_executor("ray")
    one_line_error(opener("study", "--cycles", "nedc", "--scheduler", "tcp://127.0.0.1:1"),
                   "--scheduler needs --executor dask")
    r = opener("study", "--cycles", "nedc", "--strategies", "BM2", "--duration", "5", "--executor", "dask",
               "--scheduler", "tcp://127.0.0.1:9", "--no-figures", "--no-progress", timeout=120)
    one_line_error(r, "cannot reach the Dask scheduler tcp://127.0.0.1:9")


CTRL_C_CHILD = """
import sys, time
from vehicle_sim.bench.offline.executors import LocalExecutor
print("started", flush=True)
try:
    for _ in LocalExecutor(2).map_unordered(time.sleep, [60.0] * 6):
        pass
except KeyboardInterrupt:
    sys.exit(130)
"""


def test_ctrl_c_ends_a_local_sweep_at_once_and_its_workers_with_it(root):
    # Ctrl-C in a terminal reaches the whole process group. The pool's own exit used to
    # wait for every queued run (`opener study` hung on Ctrl-C); now the sweep ends in a
    # moment, its workers with it, and no worker prints a traceback of its own.
    p = subprocess.Popen([sys.executable, "-c", CTRL_C_CHILD], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert p.stdout.readline().strip() == "started"
        time.sleep(1.5)  # the two workers are sleeping in their first runs
        t = time.monotonic()
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert p.returncode == 130 and time.monotonic() - t < 10, err
        assert "Traceback" not in err, err
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            try:
                os.killpg(p.pid, 0)  # anything left of the group (a worker still sleeping)?
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            pytest.fail("a worker process outlived the interrupted sweep")
    finally:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
