"""One contender of test_schedule_race.py, in its own process: a worker holding a delivery of a
job's scheduling task. It waits at the start line (a Redis list), then runs the task exactly as the
worker loop does and prints the outcome ("scheduled" or "duplicate").

    python race_schedule.py REDIS_URL CONSUMER DELIVERY_JSON START_KEY
"""
from __future__ import annotations

import json
import sys

from service.redis_conn import connect
from worker.loop import Worker
from worker.queue import Delivery


def main(url: str, consumer: str, delivery: str, start: str) -> int:
    r = connect(url)
    d = Delivery(**json.loads(delivery))
    worker = Worker(r, consumer=consumer)
    worker._job(d.job_id)  # load the job before the start line, so both start on equal terms
    r.rpush(f"{start}:ready", consumer)
    if r.blpop([start], timeout=60) is None:
        print("no start signal", file=sys.stderr)
        return 1
    print(worker.process(d), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:5]))
