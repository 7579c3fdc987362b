"""One executor interface for sweeps: local processes, or a Dask cluster (here a LocalCluster)."""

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
