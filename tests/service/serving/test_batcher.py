"""Concurrent /embed requests share ONNX Runtime calls without a lone request ever waiting."""

import asyncio
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from curiosity.service.serving.model_server import EmbedBatcher


class SlowEngine:
    """Records each call's batch size; the first call waits until `release` is set."""

    def __init__(self):
        self.calls: list[int] = []
        self.release = threading.Event()

    def embed_inputs(self, inputs: np.ndarray) -> np.ndarray:
        if not self.calls:
            self.release.wait(10)
        self.calls.append(len(inputs))
        return inputs[:, :1] * 2


def run(coroutine):
    """asyncio.run on a thread of its own: a browser test's fixture may hold this thread's loop."""
    with ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, coroutine).result()


def one_image(value: float) -> np.ndarray:
    return np.full((1, 3), value, dtype=np.float32)


async def embed_while_first_runs(
    batcher: EmbedBatcher, engine: SlowEngine, behind: int
) -> list[np.ndarray]:
    first = asyncio.create_task(batcher.embed(engine, one_image(0)))
    while batcher._queue is None or not batcher._queue.empty():
        await asyncio.sleep(0.01)  # until the first call has taken its request and runs
    rest = [asyncio.create_task(batcher.embed(engine, one_image(i + 1))) for i in range(behind)]
    await asyncio.sleep(0.05)
    engine.release.set()
    return await asyncio.gather(first, *rest)


def test_requests_queued_behind_a_call_share_the_next_one_without_a_wait():
    engine = SlowEngine()
    answers = run(
        embed_while_first_runs(EmbedBatcher(max_batch=8, max_wait_s=0.0), engine, behind=5)
    )
    assert engine.calls == [1, 5]
    assert [float(a[0, 0]) for a in answers] == [
        0,
        2,
        4,
        6,
        8,
        10,
    ]  # each request gets its own rows


def test_a_batch_stops_at_max_batch_images():
    engine = SlowEngine()
    run(embed_while_first_runs(EmbedBatcher(max_batch=4, max_wait_s=0.0), engine, behind=6))
    assert engine.calls == [1, 4, 2]


def test_a_lone_request_runs_at_once():
    engine = SlowEngine()
    engine.release.set()

    async def lone():
        return await asyncio.wait_for(
            EmbedBatcher(max_batch=8, max_wait_s=0.0).embed(engine, one_image(3)), 5
        )

    assert float(run(lone())[0, 0]) == 6
    assert engine.calls == [1]
