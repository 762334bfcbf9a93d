#!/usr/bin/env python3
"""Localize latency over HTTP, end to end: one client at a time, then N concurrent clients.

Sends JPEG frames (re-encoded from a scene's test PNGs at the size asked for) as raw
`image/jpeg` bodies to POST /v1/scenes/{scene}/localize and reports p50/p99 latency,
throughput and errors. Needs a running service (`scripts/demo`) and `pip install pillow`.

    python3 bench/http_localize.py --url http://127.0.0.1:8080 --scene scene-000 \
        --frames 'data/rooms/scene-000/seq-03/*.color.png' --width 640 --height 480
"""

import argparse
import glob
import io
import statistics
import threading
import time
import urllib.error
import urllib.request

from PIL import Image


def jpeg_frames(pattern, width, height, limit):
    paths = sorted(glob.glob(pattern))[:limit]
    if not paths:
        raise SystemExit(f"no frames match {pattern}")
    frames = []
    for path in paths:
        image = Image.open(path).convert("RGB").resize((width, height), Image.BILINEAR)
        buffer = io.BytesIO()
        image.save(buffer, "JPEG", quality=90)
        frames.append(buffer.getvalue())
    return frames


def localize(url, body):
    request = urllib.request.Request(url, data=body, headers={"content-type": "image/jpeg"})
    started = time.perf_counter()
    try:
        with urllib.request.urlopen(request, timeout=30) as response:
            response.read()
            ok = response.status == 200
    except (urllib.error.URLError, OSError):
        ok = False
    return time.perf_counter() - started, ok


def percentile(values, q):
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q * (len(values) - 1))))]


def report(name, latencies, errors, seconds):
    ms = [1e3 * v for v in latencies]
    print(f"| {name} | {len(ms)} | {errors} | {len(ms) / seconds:.1f} | "
          f"{statistics.median(ms):.1f} | {percentile(ms, 0.99):.1f} |")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--url", default="http://127.0.0.1:8080")
    parser.add_argument("--scene", required=True)
    parser.add_argument("--frames", required=True, help="glob of PNG frames")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--requests", type=int, default=200, help="sequential requests")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=60.0, help="concurrent phase length")
    args = parser.parse_args()

    frames = jpeg_frames(args.frames, args.width, args.height, 100)
    url = f"{args.url}/v1/scenes/{args.scene}/localize"
    focal = 525.0 * args.width / 640.0
    url += f"?fx={focal}&fy={focal}&cx={args.width / 2}&cy={args.height / 2}"
    for body in frames[:5]:
        localize(url, body)  # warm the model cache

    print("| phase | requests | errors | frames/s | p50 ms | p99 ms |")
    print("|---|---:|---:|---:|---:|---:|")
    latencies, errors = [], 0
    started = time.perf_counter()
    for i in range(args.requests):
        latency, ok = localize(url, frames[i % len(frames)])
        latencies.append(latency)
        errors += not ok
    report("1 client", latencies, errors, time.perf_counter() - started)

    lock = threading.Lock()
    latencies, counts = [], {"errors": 0}
    deadline = time.perf_counter() + args.seconds

    def client(index):
        i = index
        while time.perf_counter() < deadline:
            latency, ok = localize(url, frames[i % len(frames)])
            with lock:
                latencies.append(latency)
                counts["errors"] += not ok
            i += args.clients

    started = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(args.clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    report(f"{args.clients} clients", latencies, counts["errors"], time.perf_counter() - started)


if __name__ == "__main__":
    main()
