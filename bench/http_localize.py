#!/usr/bin/env python3
"""Localize latency over HTTP, end to end: one client at a time, then N concurrent clients,
and (with --during-job) one client while a fine-tune job trains in the same service.

Sends JPEG frames (re-encoded from a scene's test PNGs at the size asked for) as raw
`image/jpeg` bodies to POST /v1/scenes/{scene}/localize and reports p50/p99 latency,
throughput and errors. Needs a running service (`scripts/demo`) and `pip install pillow`.

    python3 bench/http_localize.py --url http://127.0.0.1:8080 --scene scene-000 \
        --frames 'data/rooms/scene-000/seq-03/*.color.png' --width 640 --height 480 \
        --during-job $PWD/data/new-room/scene-000

--during-job PATH adds a scene from a server folder (under one of the service's
--scene-root folders), measures one client while its job runs, then cancels the job.
"""

import argparse
import glob
import io
import json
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


def call(method, url, token, body=None):
    headers = {"content-type": "application/json"}
    if token:
        headers["authorization"] = f"Bearer {token}"
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, headers=headers, method=method)
    with urllib.request.urlopen(request, timeout=30) as response:
        text = response.read()
        return json.loads(text) if text else None


def sequential(url, frames, count):
    latencies, errors = [], 0
    for i in range(count):
        latency, ok = localize(url, frames[i % len(frames)])
        latencies.append(latency)
        errors += not ok
    return latencies, errors


def during_job(args, url, frames, idle_p50):
    """One client while a fine-tune job runs; the job is cancelled afterwards."""
    name = f"bench-job-{int(time.time())}"
    accepted = call("POST", f"{args.url}/v1/scenes", args.token,
                    {"name": name, "path": args.during_job})
    job = f"{args.url}/v1/jobs/{accepted['job_id']}"
    deadline = time.time() + 300
    while True:
        state = call("GET", job, args.token)
        if state["state"] == "running" and (state["progress"] or {}).get("phase") == args.job_phase:
            break
        if state["state"] not in ("queued", "running") or time.time() > deadline:
            raise SystemExit(f"the job is not {args.job_phase} within 300 s: {state}")
        time.sleep(0.5)
    started = time.perf_counter()
    latencies, errors = sequential(url, frames, args.requests)
    seconds = time.perf_counter() - started
    state = call("GET", job, args.token)
    call("DELETE", job, args.token)
    if state["state"] != "running":
        raise SystemExit(f"the job ended ({state['state']}) before the measurement did")
    report(f"1 client, fine-tune running ({state['progress'].get('phase')})",
           latencies, errors, seconds)
    p50 = statistics.median(latencies)
    print(f"\nlocalize p50 while a fine-tune runs: {1e3 * p50:.1f} ms = "
          f"{p50 / idle_p50:.2f} x idle ({1e3 * idle_p50:.1f} ms); target <= 2 x")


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
    parser.add_argument("--during-job", metavar="PATH",
                        help="server folder of a scene to fine-tune during a third phase")
    parser.add_argument("--job-phase", default="training", choices=["caching", "training"],
                        help="the job phase to measure in")
    parser.add_argument("--token", help="bearer token for adding and cancelling the job")
    args = parser.parse_args()

    frames = jpeg_frames(args.frames, args.width, args.height, 100)
    url = f"{args.url}/v1/scenes/{args.scene}/localize"
    focal = 525.0 * args.width / 640.0
    url += f"?fx={focal}&fy={focal}&cx={args.width / 2}&cy={args.height / 2}"
    for body in frames[:5]:
        localize(url, body)  # warm the model cache

    print("| phase | requests | errors | frames/s | p50 ms | p99 ms |")
    print("|---|---:|---:|---:|---:|---:|")
    started = time.perf_counter()
    latencies, errors = sequential(url, frames, args.requests)
    report("1 client", latencies, errors, time.perf_counter() - started)
    idle_p50 = statistics.median(latencies)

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
    if args.during_job:
        during_job(args, url, frames, idle_p50)


if __name__ == "__main__":
    main()
