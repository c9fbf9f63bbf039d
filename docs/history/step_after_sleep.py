"""What sleeping between states costs the companion's step, and what wins it back (docs/results.md,
issue 24's latency): the default policy's whole step (``Companion.on_odometry``) in process, CPU
time median / p99 in µs, after each way of spending the 50 ms between states.
``python docs/history/step_after_sleep.py`` (about 1 minute on the 2-core host)."""

import json
import time

import numpy as np

from benchmarks.bench_loop import companion_in_process
from flightsim.constants import CONTROL_DT_S
from policy.actor import load_actor


def busy_wait(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def main(steps: int = 80, passes: int = 2) -> None:
    with companion_in_process(load_actor("default")) as (companion, step):
        run(companion, step, steps, passes)


def run(companion, step, steps: int, passes: int) -> None:
    def before(way: str) -> None:
        if way == "sleep":
            time.sleep(CONTROL_DT_S)
        elif way.startswith("busy wait"):  # the last ms of the period awake instead of asleep
            ms = float(way.split()[2]) / 1000
            time.sleep(CONTROL_DT_S - ms)
            busy_wait(ms)
        elif way == "rehearsal 1.5 ms before, busy wait":
            time.sleep(CONTROL_DT_S - 0.0015)
            companion.warm()
            busy_wait(0.0015)
        elif way == "rehearsal 0.2 ms before":
            time.sleep(CONTROL_DT_S - 0.0002)
            companion.warm()
        elif way == "two rehearsals 1.5 ms before":
            time.sleep(CONTROL_DT_S - 0.0015)
            companion.warm()
            companion.warm()

    ways = ["hot", "sleep", "busy wait 1.5 ms", "busy wait 5 ms", "busy wait 15 ms",
            "rehearsal 1.5 ms before, busy wait", "rehearsal 0.2 ms before", "two rehearsals 1.5 ms before"]
    for _ in range(passes):
        out = {}
        for way in ways:
            samples = []
            for _ in range(steps):
                before(way)
                samples.append(step())
            out[way] = [round(float(np.percentile(samples, q)), 1) for q in (50, 99)]
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
