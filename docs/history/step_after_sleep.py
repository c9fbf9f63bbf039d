"""What sleeping between states costs the companion's step, and what wins it back (docs/results.md,
issue 24's latency): the default policy's whole step (``Companion.on_odometry``) in process, CPU
time median / p99 in µs, after each way of spending the 50 ms between states.
``python docs/history/step_after_sleep.py`` (about 1 minute on the 2-core host)."""

import json
import math
import socket
import time

import numpy as np

from flightsim.constants import CONTROL_DT_S
from mavlink_links import free_udp_port, mavlink, quiet_gc
from policy.actor import load_actor
from policy.companion import Companion


def busy_wait(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def main(steps: int = 80, passes: int = 2) -> None:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the commands' receiver
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    companion = Companion(load_actor("default"), free_udp_port(), warm_up=False)
    companion.target = ((0.0, 0.0, -1.7), None, None)
    companion.link.peer = sink.getsockname()
    quiet_gc()
    time_usec = [0]

    def step() -> float:
        time_usec[0] += int(CONTROL_DT_S * 1e6)
        msg = mavlink.MAVLink_odometry_message(
            time_usec[0], 1, 12, 0.1, 0.2, -1.6, [1.0, 0.01, 0.02, 0.0], 0.1, 0.0, 0.05, 0.01, 0.02, 0.0,
            [math.nan] * 21, [math.nan] * 21, 0, 0, 0)
        t = time.thread_time()
        companion.on_odometry(msg)
        cpu = (time.thread_time() - t) * 1e6
        try:
            while True:
                sink.recv(512)
        except BlockingIOError:
            pass
        return cpu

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
    try:
        for _ in range(passes):
            out = {}
            for way in ways:
                samples = []
                for _ in range(steps):
                    before(way)
                    samples.append(step())
                out[way] = [round(float(np.percentile(samples, q)), 1) for q in (50, 99)]
            print(json.dumps(out), flush=True)
    finally:
        companion.link.close()
        sink.close()


if __name__ == "__main__":
    main()
