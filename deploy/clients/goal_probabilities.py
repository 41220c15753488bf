#!/usr/bin/env python3
"""Subscribe to a gazeserve rig's goal probabilities with nothing but eclipse-zenoh and msgpack.

    python deploy/clients/goal_probabilities.py [--connect tcp/127.0.0.1:7447] [--rig sim] [--count N]

Each sample on ``gazeserve/<rig>/goal/probabilities/<model>`` is a msgpack map with ``kind`` =
``"goal_probabilities"``, ``v`` = 1, ``t`` (s, host monotonic clock), ``model``, ``goals`` (ids),
``probabilities`` (same order, sum 1) and ``evidence`` (observations used). See README.md.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time

import msgpack
import zenoh


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--rig", default="sim")
    ap.add_argument("--count", type=int, default=0, help="exit after N messages (0: run until Ctrl-C)")
    ap.add_argument("--timeout", type=float, default=30.0, help="give up after this many seconds without data")
    a = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # The daemon may still be starting: retry the connection until the timeout.
    deadline = time.monotonic() + a.timeout
    while True:
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError as e:
            if time.monotonic() > deadline:
                print(f"cannot reach {a.connect}: {e}", file=sys.stderr)
                return 1
            time.sleep(0.2)
    # Only hand off in the callback: zenoh calls it on its own thread.
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    sub = session.declare_subscriber(
        f"gazeserve/{a.rig}/goal/probabilities/*", lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
    )
    n = 0
    try:
        while a.count == 0 or n < a.count:
            try:
                key, payload = inbox.get(timeout=a.timeout)
            except queue.Empty:
                print(f"no goal probabilities within {a.timeout} s", file=sys.stderr)
                return 1
            msg = msgpack.unpackb(payload, raw=False)
            if msg.get("kind") != "goal_probabilities" or msg.get("v") != 1:
                print(f"{key}: unexpected kind/version {msg.get('kind')!r}/{msg.get('v')!r}", file=sys.stderr)
                continue
            best = max(range(len(msg["goals"])), key=msg["probabilities"].__getitem__)
            print(
                json.dumps(
                    {
                        "key": key,
                        "t": msg["t"],
                        "model": msg["model"],
                        "goals": msg["goals"],
                        "probabilities": msg["probabilities"],
                        "best": msg["goals"][best],
                    }
                ),
                flush=True,
            )
            n += 1
    except KeyboardInterrupt:
        pass
    finally:
        sub.undeclare()
        session.close()  # a session left open with a callback keeps the process alive
    assert "gazeserve" not in sys.modules
    return 0


if __name__ == "__main__":
    sys.exit(main())
