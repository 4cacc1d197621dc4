"""Pipeline: two latest-wins stages (describe, then register); heap tuning (vrhcf_ros.memory)."""
import os
import threading

import pytest
from waiting import wait_for

from vrhcf_ros import memory
from vrhcf_ros.worker import Pipeline


def test_second_stage_runs_while_the_first_prepares_the_next_item():
    order, lock = [], threading.Lock()
    finish_release = threading.Event()

    def prepare(item):
        with lock:
            order.append(f'prepare {item}')
        return item

    def finish(item):
        with lock:
            order.append(f'finish {item} start')
        if item == 1:
            assert finish_release.wait(10.0)
        with lock:
            order.append(f'finish {item} end')

    pipeline = Pipeline(finish, prepare=prepare, name='test')
    try:
        pipeline.submit(1)
        assert wait_for(lambda: 'finish 1 start' in order, 10.0)
        pipeline.submit(2)  # prepared while item 1 is still in the second stage
        assert wait_for(lambda: 'prepare 2' in order, 10.0)
        assert 'finish 1 end' not in order and pipeline.busy
        finish_release.set()
        assert pipeline.wait_idle(10.0)
        assert order[-2:] == ['finish 2 start', 'finish 2 end']
        assert not pipeline.busy and not pipeline.has_pending
    finally:
        assert pipeline.stop(timeout_s=2.0)
    assert not pipeline.alive


def test_latest_wins_in_each_stage_and_every_drop_is_reported():
    dropped, finished = [], []
    prepare_gate, finish_gate = threading.Event(), threading.Event()

    def prepare(item):
        if item == 'b':
            assert prepare_gate.wait(10.0)
        return item

    def finish(item):
        if item == 'a':
            assert finish_gate.wait(10.0)
        finished.append(item)

    pipeline = Pipeline(finish, prepare=prepare, on_drop=dropped.append, name='test')
    try:
        pipeline.submit('a')
        assert wait_for(lambda: pipeline.last.busy, 10.0)  # a is in the second stage
        pipeline.submit('b')
        assert wait_for(lambda: pipeline.first.busy, 10.0)  # b is being prepared
        pipeline.submit('c')
        pipeline.submit('d')  # replaces c in the first slot
        assert dropped == ['c']
        prepare_gate.set()  # b, then d, reach the second slot: d replaces b there
        assert wait_for(lambda: dropped == ['c', 'b'], 10.0)
        assert pipeline.busy
        finish_gate.set()
        assert pipeline.wait_idle(10.0)
    finally:
        pipeline.stop(timeout_s=2.0)
    assert finished == ['a', 'd'] and dropped == ['c', 'b']


def test_prepare_returning_none_ends_the_item_and_errors_are_reported():
    errors, finished = [], []

    def prepare(item):
        if item == 'bad':
            raise RuntimeError('describe failed')
        return None if item == 'done' else item

    pipeline = Pipeline(finished.append, prepare=prepare, on_error=errors.append, name='test')
    try:
        for item in ('done', 'bad', 'ok'):
            pipeline.submit(item)
            assert pipeline.wait_idle(10.0)
    finally:
        pipeline.stop(timeout_s=2.0)
    assert finished == ['ok'] and [str(e) for e in errors] == ['describe failed']


def test_one_stage_without_prepare():
    finished = []
    pipeline = Pipeline(finished.append, name='test')
    try:
        assert pipeline.stages == (pipeline.first,) and pipeline.first is pipeline.last
        pipeline.submit(1)
        assert pipeline.wait_idle(10.0) and finished == [1]
    finally:
        pipeline.stop(timeout_s=2.0)
    assert not pipeline.submit(2)  # stopped


def test_one_stage_with_threads_and_two_stages_without():
    pipeline = Pipeline(lambda item: None, name='test', threads=2)
    try:
        assert pipeline.last.threads == 2
    finally:
        assert pipeline.stop(timeout_s=2.0)
    with pytest.raises(ValueError, match='one thread per stage'):
        Pipeline(lambda item: None, prepare=lambda item: item, threads=2)


def _rss_mb():
    with open('/proc/self/statm') as statm:
        return int(statm.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2**20


@pytest.mark.skipif(not memory.available(), reason='glibc malloc_trim not available')
def test_trim_heap_returns_freed_fragmented_memory():
    # 200 MB in 8 KB blocks with every 32nd kept alive: the free space lies between live
    # blocks, where glibc does not give it back by itself.
    blocks = [bytearray(8192) for _ in range(25_600)]
    keep = blocks[::32]
    del blocks
    before = _rss_mb()
    assert memory.trim_heap()
    after = _rss_mb()
    assert before - after > 100.0, (before, after)
    assert len(keep) == 800


def test_limit_arenas_validates_its_argument():
    with pytest.raises(ValueError, match='count'):
        memory.limit_arenas(0)


def test_keep_large_blocks_validates_and_sets():
    with pytest.raises(ValueError, match='max_bytes'):
        memory.keep_large_blocks(0)
    with pytest.raises(ValueError, match='trim_above'):
        memory.keep_large_blocks(1 << 20, trim_above=-1)
    assert memory.keep_large_blocks(32 << 20) is memory.available()
    assert memory.keep_large_blocks(32 << 20, trim_above=16 << 20) is memory.available()
