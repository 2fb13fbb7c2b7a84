"""edar_rl.threads: thread counts from usable cores and processes, passive OpenMP, OMP_NUM_THREADS wins."""

from __future__ import annotations

import os

import pytest
import torch

from edar_rl.threads import configure_threads, passive_openmp_defaults, threads_per_process, usable_cores


@pytest.fixture
def _restore_threads():
    previous = torch.get_num_threads()
    yield
    torch.set_num_threads(previous)


class TestUsableCores:
    def test_affinity_without_quota(self, tmp_path):
        assert usable_cores(cgroup_root=tmp_path) == len(os.sched_getaffinity(0))

    @pytest.mark.parametrize(("text", "expected"), [("150000 100000", 1), ("max 100000", None), ("50000 100000", 1)])
    def test_cgroup_v2_quota_caps_the_affinity(self, tmp_path, text, expected):
        (tmp_path / "cpu.max").write_text(text)
        affinity = len(os.sched_getaffinity(0))
        assert usable_cores(cgroup_root=tmp_path) == (affinity if expected is None else min(affinity, expected))

    def test_cgroup_v1_quota(self, tmp_path):
        (tmp_path / "cpu").mkdir()
        (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("100000")
        (tmp_path / "cpu" / "cpu.cfs_period_us").write_text("100000")
        assert usable_cores(cgroup_root=tmp_path) == 1
        (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("-1")
        assert usable_cores(cgroup_root=tmp_path) == len(os.sched_getaffinity(0))


def test_threads_per_process_splits_the_free_cores():
    assert threads_per_process(processes=1, cores=8) == 8
    assert threads_per_process(processes=3, cores=8) == 2
    assert threads_per_process(processes=16, cores=2) == 1
    assert threads_per_process(processes=1, cores=2, busy=0.3) == 2
    assert threads_per_process(processes=1, cores=2, busy=0.8) == 1  # another job keeps a core busy
    assert threads_per_process(processes=1, cores=2, busy=5.0) == 1
    assert threads_per_process(processes=2, cores=8, busy=2.0) == 3
    with pytest.raises(ValueError, match="processes must be >= 1"):
        threads_per_process(processes=0, cores=2)


def test_configure_threads_and_the_user_override(monkeypatch, _restore_threads):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert configure_threads(processes=2, cores=4, busy=0.0) == 2 == torch.get_num_threads()
    assert configure_threads(processes=1, cores=4, busy=2.0) == 2 == torch.get_num_threads()
    monkeypatch.setattr(os, "getloadavg", lambda: (9.0, 9.0, 9.0))  # default: the load average, capped
    assert configure_threads(processes=1, cores=4) == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert configure_threads(processes=1, cores=4) == 3 == torch.get_num_threads()


def test_passive_openmp_is_a_default(monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    passive_openmp_defaults()
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    passive_openmp_defaults()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"


def test_the_cli_counts_the_workers_of_a_command(monkeypatch):
    from omegaconf import OmegaConf

    from edar_rl.cli import _computing_processes

    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert _computing_processes("evaluate", OmegaConf.create({"num_workers": 4})) == 4
    assert _computing_processes("evaluate", OmegaConf.create({"num_workers": 0})) == 1  # in-process
    assert _computing_processes("train-edar", OmegaConf.create({})) == 1
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")  # torchrun --nproc-per-node 2
    assert _computing_processes("train-policy", OmegaConf.create({})) == 2
