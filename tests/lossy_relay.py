"""A lossy UDP relay in its own process (``tests.sitl.LossyRelay`` starts and stops it).

Its own process, so that nothing the test process does (a garbage collection of a large heap, a
slow assertion) stalls the links it stands in; and its drops are drawn per direction and message
id, each from its own seeded stream, so that the Nth state or motor command of a flight is dropped
or not by the seed alone, whatever the heartbeats and telemetry in between.

Protocol: it prints ``ready PORT`` (the port clients send to) once bound; each ``stats`` line on
its stdin is answered with one JSON line ``{"passed", "dropped", "client"}``; at end of file on
stdin (the test process closed it or died) it exits.
"""

import argparse
import json
import random
import select
import socket
import sys

from mavlink_links.codec import frame_msgid

FORWARD, BACK = "forward", "back"


def message_id(datagram: bytes) -> int:
    """The MAVLink message id of a datagram's first frame (v2 or v1); -1 for anything else."""
    if len(datagram) >= 10 and datagram[0] == 0xFD:
        return frame_msgid(datagram)
    if len(datagram) >= 6 and datagram[0] == 0xFE:
        return datagram[5]
    return -1


class Drops:
    """Whether to drop a datagram: one seeded stream per (direction, message id)."""

    def __init__(self, loss: float, seed: int):
        self.loss, self.seed = loss, seed
        self.streams: dict[tuple[str, int], random.Random] = {}

    def __call__(self, direction: str, datagram: bytes) -> bool:
        key = (direction, message_id(datagram))
        if key not in self.streams:
            self.streams[key] = random.Random(f"{self.seed}:{direction}:{key[1]}")
        return self.streams[key].random() < self.loss


def run(dest_port: int, loss: float, seed: int) -> None:
    front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    front.bind(("127.0.0.1", 0))
    back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    back.bind(("127.0.0.1", 0))
    dest, client = ("127.0.0.1", dest_port), None
    drop, passed, dropped = Drops(loss, seed), 0, 0
    print(f"ready {front.getsockname()[1]}", flush=True)
    while True:
        readable, _, _ = select.select([front, back, sys.stdin], [], [])
        for source in readable:
            if source is sys.stdin:
                line = sys.stdin.readline()
                if not line:
                    return
                print(json.dumps({"passed": passed, "dropped": dropped, "client": client}), flush=True)
                continue
            try:
                data, addr = source.recvfrom(65535)
            except OSError:
                continue
            if source is front:
                client = addr
                out, to, direction = back, dest, FORWARD
            else:
                out, to, direction = front, client, BACK
            if to is None:
                continue
            if drop(direction, data):
                dropped += 1
                continue
            passed += 1
            try:
                out.sendto(data, to)
            except OSError:
                pass


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dest", type=int, required=True, help="the port it forwards to")
    p.add_argument("--loss", type=float, required=True, help="the share of datagrams dropped, each way")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    if not 0.0 <= a.loss <= 1.0:
        p.error(f"--loss must be within 0..1, got {a.loss}")
    try:
        run(a.dest, a.loss, a.seed)
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
