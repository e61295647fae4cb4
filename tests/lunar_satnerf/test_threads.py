"""Thread counts of a build: the cores the process may use (affinity, cgroup quota), shared with
the other builds running on them, explicit settings first."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest
import torch

import lunar_satnerf.threads as threads
from lunar_satnerf.errors import ConfigError
from lunar_satnerf.threads import ThreadShare, cgroup_cpu_quota, usable_cores


@pytest.fixture
def machine(monkeypatch, tmp_path):
    """A 4-core process without quota or thread settings; torch's count restored afterwards."""
    before = torch.get_num_threads()
    monkeypatch.setattr(threads, "_affinity", lambda: {0, 1, 2, 3})
    monkeypatch.setattr(threads, "cgroup_cpu_quota", lambda: None)
    monkeypatch.setattr(threads, "_load_average", lambda: 0.0)     # a quiet machine
    for var in ("OMP_NUM_THREADS", threads.THREADS_ENV):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv(threads.CLAIMS_ENV, str(tmp_path / "claims"))
    yield tmp_path / "claims"
    torch.set_num_threads(before)


def _claim(folder, pid, cpus, host=None):
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{host or socket.gethostname()}-{pid}.json"
    path.write_text(json.dumps({"host": host or socket.gethostname(), "pid": pid, "cpus": cpus}))
    return path


def test_the_cores_a_process_may_use(monkeypatch, tmp_path):
    v1q, v1p = tmp_path / "quota", tmp_path / "period"
    v1q.write_text("250000\n")
    v1p.write_text("100000\n")
    assert cgroup_cpu_quota(tmp_path / "absent", (v1q, v1p)) == 2.5
    v1q.write_text("-1\n")
    assert cgroup_cpu_quota(tmp_path / "absent", (v1q, v1p)) is None
    monkeypatch.setattr(threads, "_affinity", lambda: set(range(8)))
    monkeypatch.setattr(threads, "cgroup_cpu_quota", lambda: 2.5)
    assert usable_cores() == 3                       # the quota, rounded up, below the affinity
    monkeypatch.setattr(threads, "cgroup_cpu_quota", lambda: None)
    assert usable_cores() == 8
    monkeypatch.setattr(threads, "cgroup_cpu_quota", lambda: 0.2)
    assert usable_cores() == 1
    # the real process: what sched_getaffinity allows (taskset narrows it)
    assert usable_cores() <= len(os.sched_getaffinity(0))


def test_a_build_alone_takes_every_core_and_shares_them_with_a_second(machine):
    with ThreadShare() as share:
        assert share.threads == 4 == torch.get_num_threads() and share.claim.is_file()
        claim = json.loads(share.claim.read_text())
        assert claim["pid"] == os.getpid() and claim["cpus"] == [0, 1, 2, 3]
        other = _claim(machine, os.getppid(), [2, 3])          # a live process beside us
        share(None, None)                                      # the training callback re-balances
        assert share.threads == 2 == torch.get_num_threads() and share.changes == 1
        other.unlink()
        share(None, None)
        assert share.threads == 4 and share.changes == 2
        rep = share.report()
        assert rep["source"] == "shared" and rep["usable_cores"] == 4 and "shared by 1 build" in rep["rule"]
    assert not share.claim.exists()


def test_other_work_on_the_cores_leaves_fewer_threads(machine, monkeypatch):
    load = {"now": 25.0}                                       # crowded by work other than builds
    monkeypatch.setattr(threads, "_load_average", lambda: load["now"])
    with ThreadShare() as share:
        assert share.threads == 1 == torch.get_num_threads()
        assert share.report()["machine_load"] == 25.0 and "machine load 25.0" in share.report()["rule"]
        load["now"] = 2.4                                      # our 1 thread and 1.4 cores of others
        share(None, None)
        assert share.threads == 3
        load["now"] = 3.0                                      # our 3 threads, nothing else
        share(None, None)
        assert share.threads == 4
        _claim(machine, os.getppid(), [0, 1])                  # a second build: the claims still rule
        share(None, None)
        assert share.threads == 2


def test_dead_and_disjoint_claims_do_not_count(machine):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = _claim(machine, int(dead.stdout), [0, 1, 2, 3])
    _claim(machine, os.getppid(), [7, 8])                     # other cores
    _claim(machine, 12345, [0, 1], host="elsewhere")          # another host's claim in a shared folder
    with ThreadShare() as share:
        assert share.threads == 2 and share.builds == 2       # only the other host's overlaps
    assert not stale.exists()


def test_explicit_settings_win_and_bad_ones_are_refused(machine, monkeypatch):
    _claim(machine, os.getppid(), [0, 1, 2, 3])
    with ThreadShare(3) as share:
        assert share.threads == 3 and share.report()["source"] == "--threads"
        assert not share.claim.exists()                       # a fixed count claims nothing
    monkeypatch.setenv(threads.THREADS_ENV, "1")
    assert ThreadShare().wanted() == 1
    monkeypatch.delenv(threads.THREADS_ENV)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    share = ThreadShare()
    assert share.wanted() == 2 and share.source == "OMP_NUM_THREADS"
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert ThreadShare(worker_threads=1).wanted() == 1       # a Dask worker's threads cap the share
    for bad in (0, -2, "two", 1.5, True):
        with pytest.raises(ConfigError, match="--threads must be a positive number of threads"):
            ThreadShare(bad)
    monkeypatch.setenv(threads.THREADS_ENV, "0")
    with pytest.raises(ConfigError, match=threads.THREADS_ENV):
        ThreadShare()


def test_outside_dask_there_is_no_worker():
    assert threads.dask_worker_threads() is None


def test_build_refuses_a_bad_thread_count_before_writing(tmp_path, capsys):
    from cli.main import main

    out = tmp_path / "o"
    assert main(["build", str(tmp_path / "no_dataset_needed"), "--out", str(out), "--threads", "0"]) == 2
    assert "--threads must be a positive number of threads" in capsys.readouterr().err
    assert not out.exists()
