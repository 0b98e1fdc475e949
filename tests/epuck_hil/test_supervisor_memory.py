"""Serve mode holds a bounded amount per job: the supervisor's and the recorder's
registries stop growing after :data:`~epuck_hil.nodes.supervisor.MAX_KEPT` jobs.

No daemon, no Zenoh: a supervisor and a ``split_jobs`` recorder attached to an in-memory bus
get the messages of many jobs, then their containers and the live objects they hold are checked
against the bound. Nothing here is timed.
"""

from __future__ import annotations

import dataclasses
import gc
import itertools
from collections.abc import Iterator
from pathlib import Path, PurePath

import pytest

from epuck_hil.logs.recorder import PATHS_KEPT, Recorder
from epuck_hil.memory_bus import MemoryBus, MemoryNetwork
from epuck_hil.nodes.supervisor import MAX_KEPT, RunConfig, Supervisor
from tests.epuck_hil.test_messages import SAMPLES

pytestmark = pytest.mark.timeout(120)

ROBOT = "epuck"


def _job_messages(job: str) -> list[tuple[str, object]]:
    """The bus messages of one serve-mode job, in order (request, learned, pose, result)."""
    return [
        ("job/request", dataclasses.replace(SAMPLES["job/request"], job=job)),
        ("learner/generation", dataclasses.replace(SAMPLES["learner/generation"], job=job)),
        ("learner/result", dataclasses.replace(SAMPLES["learner/result"], job=job)),
        ("exec/pose", SAMPLES["exec/pose"]),
        ("link/status", SAMPLES["link/status"]),
        ("exec/result", dataclasses.replace(SAMPLES["exec/result"], job=job)),
        ("fault", dataclasses.replace(SAMPLES["fault"], detail=f"job {job}")),
    ]


class _Serve:
    """A supervisor and a ``split_jobs`` recorder on an in-memory bus, as in serve mode."""

    def __init__(self, tmp_path: Path) -> None:
        self.sup = Supervisor(RunConfig(log_dir=str(tmp_path), quiet=True), out=lambda _: None,
                              results=lambda _: None)
        self.names = (tmp_path / f"{i:05d}.mcap" for i in itertools.count(1))
        self.first = tmp_path / "00000.mcap"
        self.rec = Recorder(self.first, ROBOT, {"command": "run"}, split_jobs=True,
                            path_factory=lambda: next(self.names), on_rotate=self.sup.on_rotate)
        self.sup.log_path, self.sup.log_paths, self.sup.log_count = self.first, [self.first], 1
        self.network = MemoryNetwork()
        self.hub = MemoryBus(self.network, ROBOT, source="supervisor")
        self.rec.attach(self.hub)
        self.sup.attach(self.hub)
        self.nodes = MemoryBus(self.network, ROBOT, source="nodes")
        self.jobs = 0

    def run_jobs(self, count: int) -> None:
        """Publish ``count`` more jobs; each finished file is deleted (disk only)."""
        for _ in range(count):
            self.jobs += 1
            for suffix, msg in _job_messages(f"job{self.jobs:05d}"):
                self.nodes.publish(suffix, msg)  # type: ignore[arg-type]
            assert self.network.settle()
            for path in self.rec.paths[:-1]:
                path.unlink(missing_ok=True)

    def close(self) -> None:
        """Close the buses and the recorder (finishes the last file)."""
        self.nodes.close()
        self.hub.close()
        self.network.stop()
        self.rec.close()


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[_Serve]:
    """A :class:`_Serve` rig in ``tmp_path``, closed afterwards."""
    rig = _Serve(tmp_path)
    yield rig
    rig.close()


def test_per_job_registries_are_bounded(serve: _Serve) -> None:
    """After 3 × MAX_KEPT jobs every per-job container holds at most MAX_KEPT entries."""
    jobs = 3 * MAX_KEPT
    serve.run_jobs(jobs)
    sup, rec = serve.sup, serve.rec
    assert sup.log_count == rec.files_written == jobs + 1
    assert len(sup.log_paths) == MAX_KEPT and len(rec.paths) == PATHS_KEPT
    assert sup.log_paths[-1] == rec.path == rec.paths[-1], "the newest file is kept"
    assert sup.log_paths == rec.paths[-MAX_KEPT:]
    assert len(sup._results) == len(sup._learned) == MAX_KEPT
    assert list(sup._results)[-1] == f"job{jobs:05d}", "the newest result is kept"
    assert len(sup._faults) == MAX_KEPT and sup._fault_count == jobs
    # what is kept per job is the outcome and figures only, not paths or parameters
    assert all(r.executed_path == [] for r in sup._results.values())
    assert all(r.path == [] and r.parameters == {} for r in sup._learned.values())


def test_rotation_still_refuses_a_recent_path(serve: _Serve) -> None:
    """The bounded ``paths`` still guards the files a path factory could hand out again."""
    serve.run_jobs(PATHS_KEPT + 5)
    with pytest.raises(ValueError, match="already written"):
        serve.rec.rotate(serve.rec.paths[0])


def _census() -> tuple[int, int]:
    """Live gc-tracked objects, and how many of them are paths (after a full collection)."""
    gc.collect()
    objects = gc.get_objects()
    return len(objects), sum(isinstance(o, PurePath) for o in objects)


def test_live_objects_are_flat_once_the_caches_are_full(serve: _Serve) -> None:
    """Past MAX_KEPT jobs, 200 more jobs leave no more live Python objects behind.

    (``Recorder.paths`` and ``Supervisor.log_paths`` keep the newest file names only.)
    """
    serve.run_jobs(MAX_KEPT + 10)  # every bounded cache full
    objects, paths = _census()
    more = 200
    serve.run_jobs(more)
    objects_after, paths_after = _census()
    assert paths_after - paths <= 0, f"{paths_after - paths} more paths after {more} jobs"
    assert objects_after - objects < more // 4, (
        f"{objects_after - objects} more live objects after {more} jobs")
