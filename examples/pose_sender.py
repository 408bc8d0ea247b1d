#!/usr/bin/env python3
"""Publish object poses to farl's `perception` estimator, to check the wiring before a detector
is plugged in (docs/hardware.md, "External perception").

Each message is one line of JSON in a UDP datagram, version 1 of the pose message:

    {"v": 1, "t": 12.345, "id": "object", "p": [x, y, z], "c": 1.0}

with `p` in the task frame (metres). Poses come from one of:

    --static X Y Z               the object standing still
    --circle CX CY RADIUS PERIOD the object moving round a circle (a moving target), z = 0.02
    --file POSES.jsonl           lines of {"id": ..., "p": [...]} (or whole messages), replayed
                                 in order at --rate, looping

Examples:

    python3 examples/pose_sender.py --to 127.0.0.1:5005 --static 0.0 0.62 0.02
    python3 examples/pose_sender.py --circle 0.0 0.65 0.05 4 --rate 5 --duration 60

Only the Python standard library is used.
"""

import argparse
import itertools
import json
import math
import socket
import sys
import time

VERSION = 1


def host_port(text):
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def poses_from_file(path):
    """(id, position) pairs of a JSON-lines file, checked up front."""
    out = []
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                m = json.loads(line)
                p = [float(v) for v in m["p"]]
            except (ValueError, KeyError, TypeError) as e:
                sys.exit(f"{path}:{n}: not a pose line ({e})")
            if len(p) != 3 or not all(math.isfinite(v) for v in p):
                sys.exit(f"{path}:{n}: `p` must be 3 finite numbers")
            out.append((m.get("id", "object"), p))
    if not out:
        sys.exit(f"{path}: no poses")
    return out


def pose_stream(args):
    """An endless iterator of (id, position), one per period."""
    if args.static:
        return itertools.repeat(("object", list(args.static)))
    if args.circle:
        cx, cy, radius, period = args.circle
        dt = 1.0 / args.rate

        def circle():
            for k in itertools.count():
                a = 2.0 * math.pi * k * dt / period
                yield "object", [cx + radius * math.cos(a), cy + radius * math.sin(a), 0.02]

        return circle()
    return itertools.cycle(poses_from_file(args.file))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--to", type=host_port, default=("127.0.0.1", 5005), help="HOST:PORT of the estimator")
    ap.add_argument("--rate", type=float, default=20.0, help="messages per second (default 20)")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: never)")
    ap.add_argument("--confidence", type=float, default=1.0, help="the `c` field (default 1)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--static", type=float, nargs=3, metavar=("X", "Y", "Z"))
    src.add_argument("--circle", type=float, nargs=4, metavar=("CX", "CY", "RADIUS", "PERIOD"))
    src.add_argument("--file")
    args = ap.parse_args()
    if not (args.rate > 0 and math.isfinite(args.rate)):
        sys.exit("--rate must be a positive number")
    if args.circle and args.circle[3] <= 0:
        sys.exit("--circle's PERIOD must be positive")

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start = time.monotonic()
    sent = 0
    for ident, p in pose_stream(args):
        now = time.monotonic()
        if args.duration is not None and now - start >= args.duration:
            break
        msg = {"v": VERSION, "t": round(now - start, 6), "id": ident, "p": p, "c": args.confidence}
        sock.sendto((json.dumps(msg) + "\n").encode(), args.to)
        sent += 1
        # Hold the rate from the start, not from the last send, so it does not drift.
        time.sleep(max(0.0, start + sent / args.rate - time.monotonic()))
    print(f"sent {sent} poses to {args.to[0]}:{args.to[1]}", file=sys.stderr)


if __name__ == "__main__":
    main()
