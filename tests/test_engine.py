"""fsae_wheelload.engine: ordered outcomes, isolated failures, same results in process and on a LocalCluster."""

from __future__ import annotations

import math

import pytest

from fsae_wheelload.engine import EngineConfig, map_tasks


def _sqrt_or_fail(x: int) -> float:
    if x == 3:
        raise ValueError("corrupt input 3")
    return math.sqrt(x)


TASKS = [(f"k{i}", (i,), {}) for i in range(6)]


def test_in_process_keeps_order_and_isolates_the_failure():
    out = map_tasks(_sqrt_or_fail, TASKS, EngineConfig(workers=0), progress=None)
    assert [o.key for o in out] == [t[0] for t in TASKS]
    assert [o.ok for o in out] == [True, True, True, False, True, True]
    assert "ValueError: corrupt input 3" in out[3].error
    assert out[4].value == 2.0


def test_local_cluster_gives_the_in_process_results():
    pytest.importorskip("distributed")
    seq = map_tasks(_sqrt_or_fail, TASKS, EngineConfig(workers=0), progress=None)
    dist = map_tasks(_sqrt_or_fail, TASKS, EngineConfig(workers=2), progress=None)
    assert [(o.key, o.value, o.ok) for o in dist] == [(o.key, o.value, o.ok) for o in seq]


def test_scheduler_address_from_the_environment(monkeypatch):
    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", "tcp://10.0.0.5:8786")
    assert EngineConfig().resolved_scheduler() == "tcp://10.0.0.5:8786"
    assert EngineConfig(scheduler="tcp://h:1").resolved_scheduler() == "tcp://h:1"
    assert "10.0.0.5" in EngineConfig().describe()


def test_on_done_sees_every_outcome_once():
    seen = []
    out = map_tasks(_sqrt_or_fail, TASKS, EngineConfig(workers=0), progress=None,
                    on_done=lambda i, o: seen.append((i, o.key, o.ok)))
    assert sorted(seen) == [(i, o.key, o.ok) for i, o in enumerate(out)]
