"""Bulk work split over threads (model/bulk.py): the chunks, the order of results, errors, and
the same bits with one thread or several."""

import threading
from pathlib import Path

import pytest
import torch

from model import bulk
from model.bundle import load_bundle
from model.humans import HumanModel
from service.generate import SampleJob, run_sample
from service.gltf import GlbTemplate

BUNDLE = Path(__file__).resolve().parent.parent / "checkpoints" / "default"


@pytest.fixture
def threads():
    """Configure the pool for a test, then back to the caller's thread alone."""
    yield bulk.configure
    bulk.configure(1)


@pytest.mark.parametrize("count", [0, 1, 7, 8, 15, 16, 17, 64, 100])
def test_chunks_cover_the_range_in_order_none_too_small(threads, count):
    threads(3)
    ranges = bulk.chunks(count)
    assert [i for start, stop in ranges for i in range(start, stop)] == list(range(count))
    assert len(ranges) == max(1, min(3, count // bulk.MIN_CHUNK))
    assert all(stop - start >= bulk.MIN_CHUNK for start, stop in ranges) or len(ranges) == 1


def test_run_returns_results_in_order_from_several_threads(threads):
    threads(2)
    names = []

    def work(start, stop):
        names.append(threading.current_thread().name)
        return list(range(start, stop))

    assert [i for part in bulk.run(work, 40) for i in part] == list(range(40))
    assert len(set(names)) == 2
    names.clear()
    assert bulk.run(work, 10) == [list(range(10))]  # too few to split
    assert names == [threading.current_thread().name]


def test_an_error_in_any_chunk_is_raised_after_all_have_ended(threads):
    threads(2)
    ended = []

    def work(start, stop):
        if start > 0:
            raise ValueError(f"chunk at {start}")
        ended.append(start)

    with pytest.raises(ValueError, match="chunk at 20"):
        bulk.run(work, 40)
    assert ended == [0]
    with pytest.raises(ValueError, match="at least 1"):
        bulk.configure(0)


@pytest.mark.parametrize("what", ["human", "shape"])
def test_a_bulk_request_has_the_same_bytes_on_one_thread_or_two(threads, what):
    torch.set_num_threads(1)
    bundle = load_bundle(BUNDLE, "cpu")
    humans, glb = HumanModel(bundle, "cpu"), GlbTemplate.from_bundle(bundle)
    outputs = []
    for count in (1, 2):
        threads(count)
        outputs.append([run_sample(humans, glb, SampleJob(what=what, fmt=fmt, count=40,
                                                          seed=11)).body
                        for fmt in ("glb", "json")])
    assert outputs[0] == outputs[1]
